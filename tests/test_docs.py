"""The docs a newcomer reads: a README of one screenful's depth, links that stay in the repository and resolve,
no internal issue numbers, and result tables whose every cell is the eval record in results/ it is read from."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", ROOT / "data" / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def test_the_readme_is_at_most_200_lines():
    assert len((ROOT / "README.md").read_text().splitlines()) <= 200


def test_every_relative_link_resolves_inside_the_repository():
    for page in PAGES:
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", page.read_text()):
            if re.match(r"[a-z]+://", target) or target.startswith("mailto:"):
                continue
            path = (page.parent / target).resolve()
            assert path.is_relative_to(ROOT), f"{page.name}: {target} leaves the repository"
            assert path.exists(), f"{page.name}: {target} does not exist"


def test_no_page_names_an_internal_issue_or_a_folder_outside_the_repository():
    for page in PAGES:
        text = page.read_text()
        assert not re.search(r"\bissues? #?\d+", text, re.I), page.name
        assert "../shared" not in text, page.name


# The README's results table, row by row: the eval record (`capstrain eval --compare`'s results.json) it is read
# from, kept in results/ (results/README.md: the command and commit of each).
RESULT_ROWS = {"real drone recordings": "real-default-s0.json", "embedded, junction scenes": "embedded-default-s0.json"}


def _expected_cells(record: dict) -> list[str]:
    """What eval's record says the row's cells are: ADE / FDE at 6 s of the capsule, states-only, constant
    velocity and oracle rows, the capsule's ADE over constant velocity's and the oracle's, and the map's gain."""
    from capsprep.train.eval.report import yardstick  # the ratios and the gain as eval prints them

    six = {k: (v["ade"][-1], v["fde"][-1]) for k, v in record.items()}
    cells = [f"{six[k][0]:.2f} / {six[k][1]:.2f}" for k in ("capsule", "states", "const_vel_heading", "physics_oracle")]
    y = yardstick(record, "capsule", "states")
    return [*cells, f"{y['ade6_cv']:.2f}", f"{y['ade6_oracle']:.2f}",
            f"{100 * y['map_gain_fde6']:+.1f} %".replace("-", "−")]


def test_the_readmes_results_table_is_what_eval_recorded():
    import json

    rows = {}
    for line in (ROOT / "README.md").read_text().splitlines():
        cells = [c.strip().replace("*", "") for c in line.strip().strip("|").split("|")]
        for start, name in RESULT_ROWS.items():
            if line.startswith("| " + start):
                rows[name] = cells[1:8]
                samples = int(re.search(r"\(val, ([\d,]+)", cells[0]).group(1).replace(",", ""))
                record = json.loads((ROOT / "results" / name).read_text())
                assert {v["n"] for v in record.values()} == {samples}, f"{name}: the row's sample count"
    assert set(rows) == set(RESULT_ROWS.values()), "a results row of the README is missing"
    paper = next(line for line in (ROOT / "README.md").read_text().splitlines() if line.startswith("| paper, real"))
    from capsprep.train.experiments.tables import PAPER_6S

    cap, cv, oracle = PAPER_6S["Capsule_rho"], PAPER_6S["const_vel_heading"], PAPER_6S["physics_oracle"]
    assert [c.strip() for c in paper.strip().strip("|").split("|")][1:] == [
        f"{cap[0]:.2f} / {cap[1]:.2f}", "–", f"{cv[0]:.2f} / {cv[1]:.2f}", f"{oracle[0]:.2f} / {oracle[1]:.2f}",
        f"{cap[0] / cv[0]:.2f}", f"{cap[0] / oracle[0]:.2f}", "–"], "the paper's row: its Table I"
    for name, cells in rows.items():
        record = json.loads((ROOT / "results" / name).read_text())
        assert cells == _expected_cells(record), name


def test_the_embedded_table_of_results_md_is_what_eval_recorded():
    import json

    record = json.loads((ROOT / "results" / "embedded-default-s0.json").read_text())
    rows = {"| Capsule_1 (quick": "capsule", "| States only (no map), same profile": "states",
            "| Const. vel. & heading": "const_vel_heading", "| Physics oracle": "physics_oracle"}
    table = (ROOT / "docs" / "results.md").read_text().split("## `make train`", 1)[1].split("\n\n", 2)[1]
    seen = set()
    for line in table.splitlines():
        for start, model in rows.items():
            if line.startswith(start):
                cells = [c.strip() for c in line.strip().strip("|").split("|")][1:7]
                want = [f"{a:.2f}/{f:.2f}" for a, f in zip(record[model]["ade"], record[model]["fde"], strict=True)]
                assert cells == want, model
                seen.add(model)
    assert seen == set(rows.values())


def _record(name: str) -> dict:
    import json

    return json.loads((ROOT / "results" / name).read_text())


def _horizon_cells(record: dict, model: str) -> list[str]:
    return [f"{a:.2f}/{f:.2f}" for a, f in zip(record[model]["ade"], record[model]["fde"], strict=True)]


def test_the_recipes_tables_are_what_eval_recorded():
    import numpy as np

    page = (ROOT / "docs" / "real-data.md").read_text()
    record = _record("real-default-s0.json")
    rows = {"| **Capsule_1 (quick: the default)**": "capsule", "| States only, same profile": "states",
            "| Const. vel. & heading": "const_vel_heading", "| Physics oracle": "physics_oracle"}
    for start, model in rows.items():
        line = next(line for line in page.splitlines() if line.startswith(start))
        assert [c.strip().replace("*", "") for c in line.strip("|").split("|")][1:7] == _horizon_cells(record, model)
    from capsprep.train.eval.report import yardstick, yardstick_line

    assert f"```\n{yardstick_line(record, 'capsule', 'states')}\n```" in page, "the yardstick line is eval's"
    y = yardstick(record, "capsule", "states")
    cap, cv, oracle, states = (record[k] for k in ("capsule", "const_vel_heading", "physics_oracle", "states"))
    targets = {"constant velocity": (f"{cap['ade'][-1]:.3f} / {cv['ade'][-1]:.3f}", y["ade6_cv"]),
               "the physics oracle": (f"{cap['ade'][-1]:.3f} / {oracle['ade'][-1]:.3f}", y["ade6_oracle"])}
    for line in page.splitlines():
        if m := re.match(r"\| capsule ADE@6s ≤ ([\d.]+) × (constant velocity|the physics oracle) \| (.+?) = "
                         r"\*\*([\d.]+)\*\*.*\| (met|not met) \|$", line):
            quotient, ratio = targets.pop(m[2])
            assert (m[3], m[4], m[5]) == (quotient, f"{ratio:.3f}", "met" if ratio <= float(m[1]) else "not met"), line
        if m := re.match(r"\| the map beats states only by ≥ (\d+) % .*\| \((.+?)\) / (.+?) = \*\*(.+?) %\*\* "
                         r"\| (met|not met) \|$", line):
            gain = 100 * y["map_gain_fde6"]
            assert (m[2], m[3], m[4], m[5]) == (f"{states['fde'][-1]:.3f} − {cap['fde'][-1]:.3f}",
                                                f"{states['fde'][-1]:.3f}", f"{gain:+.1f}",
                                                "met" if gain >= float(m[1]) else "not met"), line
            targets["gain"] = None
    assert targets == {"gain": None}, "a target row of real-data.md is missing"
    recipes = {"default": "default", "the paper's five": "five", "z floor alone": "zfloor", "layers alone": "layers",
               "warm-up 100 steps": "warmup", "default at 20 m": "w20", "40 m window, now the default": "default"}
    leads = [(line, re.match(rf"\| (real|straights|embedded), ({'|'.join(recipes)}) \|", line))
             for line in page.split("## The leads, decided", 1)[1].splitlines()]
    leads = [(line, m) for line, m in leads if m]
    assert len(leads) >= 4
    for line, m in leads:
        runs = [_record(f"{m[1]}-{recipes[m[2]]}-s{seed}.json")["capsule"] for seed in (0, 1)]
        ade, fde = np.array([r["ade"][-1] for r in runs]), np.array([r["fde"][-1] for r in runs])
        want = [*(f"{a:.2f} / {f:.2f}" for a, f in zip(ade, fde, strict=True)), f"{ade.mean():.2f} / {fde.mean():.2f}",
                f"{np.ptp(ade):.2f} / {np.ptp(fde):.2f}"]
        assert [c.strip() for c in line.strip().strip("|").split("|")][1:] == want, line


def test_the_recipes_small_data_rows_are_what_fit_and_eval_recorded():
    import json

    page = (ROOT / "docs" / "real-data.md").read_text().split("## Small data, at the paper's five", 1)[1]
    rows = [line for line in page.splitlines() if re.match(r"\| \d+ % \(", line)]
    assert len(rows) == 2
    for line in rows:
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        share = {"10": "0.1", "25": "0.25"}[cells[0].split()[0]]
        epochs = [json.loads(x) for x in (ROOT / "results" / f"real-five-frac{share}-s0.metrics.jsonl")
                  .read_text().splitlines()]
        best = min(epochs, key=lambda e: e["val_ade"][-1])
        caps, oracle = (_record(f"real-five-frac{share}-s0.json")[k] for k in ("capsule", "physics_oracle"))
        assert cells[0] == f"{cells[0].split()[0]} % ({epochs[-1]['train_samples']:,})"
        assert cells[1:] == [str(best["epoch"]), f"{epochs[0]['train_loss']:.1f} → {epochs[-1]['train_loss']:.1f}",
                             f"{epochs[0]['val_ade'][-1]:.2f} → {best['val_ade'][-1]:.2f}",
                             f"{caps['ade'][-1]:.2f} / {caps['fde'][-1]:.2f}",
                             f"{caps['ade'][-1] / oracle['ade'][-1]:.2f}"]


@pytest.mark.parametrize("window, prefix", [("40 m", "real-default-"), ("20 m", "real-w20-")])
def test_the_small_data_rows_at_each_default_are_what_fit_and_eval_recorded(window, prefix):
    """Each row of real-data.md's small-data table at a default: its model's epochs (best, train loss, selection
    ADE) from fit's metrics, its val scores and ratio to the oracle from eval's record, the map's gain over the
    states-only twin for the capsule trained from scratch."""
    import json

    page = (ROOT / "docs" / "real-data.md").read_text()
    page = page.split(f"## Small data, at the {window} default", 1)[1].split("\n## ")[0]
    rows = [line for line in page.splitlines() if re.match(r"\| \d+ % \(", line)]
    models = {"capsule": ("s0", "s0", "capsule"), "states only": ("states-s0", "s0", "states"),
              "capsule from the embedded run": ("init-s0", "init-s0", "capsule"),
              "capsule, weight decay 1": ("wd1-s0", "wd1-s0", "capsule")}
    assert len(rows) >= 6
    for line in rows:
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        share = cells[0].split()[0]
        tag = {"10": "frac0.1-", "25": "frac0.25-", "100": ""}[share]
        fit_of, record_of, key = models[cells[1]]
        epochs = [json.loads(x) for x in (ROOT / "results" / f"{prefix}{tag}{fit_of}.metrics.jsonl")
                  .read_text().splitlines()]
        best = min(epochs, key=lambda e: e["val_ade"][-1])
        record = _record(f"{prefix}{tag}{record_of}.json")
        m, oracle = record[key], record["physics_oracle"]
        gain = "–"
        if key == "capsule" and "states" in record:
            gain = f"{100 * (record['states']['fde'][-1] - m['fde'][-1]) / record['states']['fde'][-1]:+.1f} %"
        assert cells == [f"{share} % ({epochs[-1]['train_samples']:,})", cells[1], str(best["epoch"]),
                         f"{epochs[0]['train_loss']:.1f} → {epochs[-1]['train_loss']:.1f}",
                         f"{epochs[0]['val_ade'][-1]:.2f} → {best['val_ade'][-1]:.2f}",
                         f"{m['ade'][-1]:.2f} / {m['fde'][-1]:.2f}", f"{m['ade'][-1] / oracle['ade'][-1]:.2f}",
                         gain], line


# A measured number: an error or a ratio with two or more decimals, a ratio (×, x), a percentage, a rate, a
# duration in ms or min, a size. Versions (2.14.1) and the design's constants (2 Hz, 20 m, 0.5 m/px) are not.
MEASURED = re.compile(r"(?<![\w.])(?:\d[\d,]*\.\d{2,}(?![\d.])|\d[\d,]*(?:\.\d+)?(?=\s?(?:[×x](?!\s?\d)\b|%|ms\b|min\b"
                      r"|MB\b|GB\b|GiB\b|samples/s|images/s|crops/s|GFLOP)))")
SOURCES = re.compile(r"<!-- numbers from: (.+?) -->")
DATED = re.compile(r"\b20\d\d-\d\d-\d\d\b")  # a line that says on which day it was measured
HISTORY = {"real-data-history.md", "benchmarks-history.md", "results-history.md", "decisions-history.md"}  # dated logs


def _numbers_of(path: Path) -> set[str]:
    """The numbers a source file holds, as a page may write them: a table's cells as they are, a JSON
    record's every number at 0 to 3 decimals (with and without thousands' commas)."""
    import json

    text = path.read_text()
    if path.suffix != ".json":  # a number, and the same rounded to fewer decimals (2.379: 2.38, 2.4)
        return {f"{float(m):.{d}f}" if d < len(m.split(".")[1]) else m
                for m in (m.replace(",", "") for m in re.findall(r"\d[\d,]*\.\d+", text)) for d in range(4)} | \
            {m.replace(",", "") for m in re.findall(r"\d[\d,]*(?:\.\d+)?", text)}
    found: set[str] = set()

    def walk(v):
        if isinstance(v, dict):
            for x in v.values():
                walk(x)
        elif isinstance(v, list):
            for x in v:
                walk(x)
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            found.update(f"{v:.{d}f}" for d in range(4))

    data = json.loads(text)
    walk(data)
    if path.parent.name == "results" and {"capsule", "states", "const_vel_heading", "physics_oracle"} <= set(data):
        from capsprep.train.eval.report import yardstick  # the ratios and the gain eval prints from the record

        for key, v in yardstick(data, "capsule", "states").items():
            walk(100 * v if key == "map_gain_fde6" else v)
    return found


# The table rows that a test above computes from their records, cell by cell (means, spreads, ratios and gains
# included), so the scan below need not find each of their numbers in a file.
CHECKED_ROWS = {"README.md": r"\| (real drone recordings|embedded, junction scenes \(val|paper, real nuScenes)",
                "docs/real-data.md": r"\| (\*\*Capsule_1 \(quick: the default\)\*\*|States only, same profile|"
                                     r"Const\. vel\. & heading|Physics oracle|real, |straights, |embedded, |\d+ % \(|"
                                     r"capsule ADE@6s ≤|the map beats states)"}


def test_every_measured_number_of_a_current_page_comes_from_a_file_it_names():
    """A page's section (up to its next heading) names its sources in a `<!-- numbers from: FILE … -->` line;
    each measured number in it must be one its sources hold, or its line must give the day it was measured.
    A bench's record block is its record's rendering (the test below). Dated history pages keep what was
    measured on the day, and are not checked."""
    from bench import record

    bad = []
    for page in PAGES:
        if page.name in HISTORY:
            continue
        # A fenced block is a command and what it printed; an inline code span is an option's value.
        text = re.sub(r"\n```.*?\n```", "", record.BLOCK.sub("", page.read_text()), flags=re.S)
        text = re.sub(r"`[^`\n]*`", "", text)
        for section in re.split(r"\n(?=#+ )", text):
            known: set[str] = set()
            for names in SOURCES.findall(section):
                for name in names.split():
                    known |= _numbers_of(ROOT / name)
            checked = CHECKED_ROWS.get(str(page.relative_to(ROOT)))
            for line in section.splitlines():
                if DATED.search(line) or (checked and re.match(checked, line)):
                    continue
                for n in MEASURED.findall(line):
                    if n.replace(",", "") not in known:
                        bad.append(f"{page.relative_to(ROOT)}: {n} in {line.strip()[:90]!r}")
    assert not bad, f"{len(bad)} numbers with no source:\n" + "\n".join(bad)


def test_every_block_of_benchmarks_md_is_its_records_rendering():
    from bench import record

    blocks = list(record.BLOCK.finditer(record.DOC.read_text()))
    assert {m["name"] for m in blocks} == {p.stem for p in record.RECORDS.glob("*.json")}
    for m in blocks:
        assert m[0] == record.render(m["name"]), f"{m['name']}: `python -m bench.record` rewrites it"
