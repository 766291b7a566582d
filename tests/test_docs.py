"""The docs a newcomer reads: a README of one screenful's depth, links that stay in the repository and resolve,
no internal issue numbers, and result tables whose every cell is the eval record in results/ it is read from."""

from __future__ import annotations

import re
from pathlib import Path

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
RESULT_ROWS = {"real drone recordings": "real-default-s0.json", "embedded": "embedded-default-s0.json"}


def _expected_cells(record: dict) -> list[str]:
    """What eval's record says the row's cells are: ADE / FDE at 6 s of the capsule, states-only, constant
    velocity and oracle rows, the capsule's ADE over constant velocity's and the oracle's, and the map's gain."""
    six = {k: (v["ade"][-1], v["fde"][-1]) for k, v in record.items()}
    cells = [f"{six[k][0]:.2f} / {six[k][1]:.2f}" for k in ("capsule", "states", "const_vel_heading", "physics_oracle")]
    cap, cv, oracle, states = six["capsule"], six["const_vel_heading"], six["physics_oracle"], six["states"]
    gain = 100 * (states[1] - cap[1]) / states[1]
    return [*cells, f"{cap[0] / cv[0]:.2f}", f"{cap[0] / oracle[0]:.2f}", f"{gain:+.1f} %".replace("-", "−")]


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
    recipes = {"default": "default", "leads": "leads", "z floor alone": "zfloor", "layers alone": "layers"}
    leads = [(line, re.match(rf"\| (real|embedded), ({'|'.join(recipes)}) \|", line))
             for line in page.split("## Next: the leads", 1)[1].splitlines()]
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

    page = (ROOT / "docs" / "real-data.md").read_text().split("## Small data, at today's default", 1)[1]
    rows = [line for line in page.splitlines() if re.match(r"\| \d+ % \(", line)]
    assert len(rows) == 2
    for line in rows:
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        share = {"10": "0.1", "25": "0.25"}[cells[0].split()[0]]
        epochs = [json.loads(x) for x in (ROOT / "results" / f"real-default-frac{share}-s0.metrics.jsonl")
                  .read_text().splitlines()]
        best = min(epochs, key=lambda e: e["val_ade"][-1])
        caps, oracle = (_record(f"real-default-frac{share}-s0.json")[k] for k in ("capsule", "physics_oracle"))
        assert cells[0] == f"{cells[0].split()[0]} % ({epochs[-1]['train_samples']:,})"
        assert cells[1:] == [str(best["epoch"]), f"{epochs[0]['train_loss']:.1f} → {epochs[-1]['train_loss']:.1f}",
                             f"{epochs[0]['val_ade'][-1]:.2f} → {best['val_ade'][-1]:.2f}",
                             f"{caps['ade'][-1]:.2f} / {caps['fde'][-1]:.2f}",
                             f"{caps['ade'][-1] / oracle['ade'][-1]:.2f}"]
