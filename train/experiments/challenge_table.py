"""`capstrain challenge-table`: every table row's submission scored by the devkit's challenge metrics.

`capstrain tables` leaves, for each row of Table I, Table II and the multi-modal rows, a
submission `RUNS/<row>/predictions_<split>.json` (up to 25 modes) and the physics baselines'
in `RUNS/baselines/`. This step scores them all with one devkit setup (`challenge.Scorer`; a
submission whose metrics JSON is newer is not scored again) and writes `challenge.md` / `.json`.

Reference rows are published numbers on real nuScenes, cited; a metric a source does not give
stays empty rather than guessed.
"""

from __future__ import annotations

import json
from pathlib import Path

from capsprep.pipeline.devkit.challenge import Scorer, metrics_path, metrics_table
from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.store.atomic import write_text
from capsprep.pipeline.store.readers import read_json
from capsprep.train.experiments.tables import BASELINES, CHALLENGE_TABLES, PAPER_6S

COLUMNS = ("MinADE_1", "MinADE_5", "MinADE_10", "MinFDE_1", "MinFDE_5", "MinFDE_10", "MissRate_2_5",
           "MissRate_2_10", "OffRoadRate")
# Dulian & Murray, Table II: single-mode ADE/FDE at 6 s on real nuScenes, i.e. MinADE_1 / MinFDE_1 (the
# numbers are the tables' PAPER_6S; here under Table II's labels).
PUBLISHED = tuple((label, PAPER_6S[key]) for label, key in (
    ("Const. vel. & heading", "const_vel_heading"), ("Physics oracle", "physics_oracle"),
    ("MTP (1 mode)", "MTP (1 mode)"), ("CoverNet, epsilon 8 m (64 modes)", "CoverNet, epsilon 8 m"),
    ("CoverNet, epsilon 4 m (415)", "CoverNet, epsilon 4 m"),
    ("CoverNet, epsilon 2 m (2,206)", "CoverNet, epsilon 2 m"),
    ("Capsule (final, Capsule_rho)", "Capsule_rho")))
SOURCE = "Dulian & Murray, Table II (real nuScenes; single mode: MinADE_1 = ADE@6s, MinFDE_1 = FDE@6s)"
# The nuScenes prediction leaderboard (test server) as compiled in the README of the GitHub repository
# sharmasushil/Online-Map-Uncertainty-: MinADE_5, MinADE_10, MissRate_2_5, MissRate_2_10. Not checked against
# the papers; the other columns are not in the compilation.
LEADERBOARD_COLUMNS = ("MinADE_5", "MinADE_10", "MissRate_2_5", "MissRate_2_10")
LEADERBOARD = (
    ("CoverNet", (2.62, 1.92, 0.76, 0.64)), ("MTP", (2.22, 1.74, 0.74, 0.67)),
    ("Trajectron++", (1.88, 1.51, 0.70, 0.64)), ("MultiPath", (1.78, 1.55, 0.78, 0.76)),
    ("MHA-JAM", (1.85, 1.24, 0.60, 0.46)), ("Const. vel. and yaw", (4.61, 4.61, 0.91, 0.91)))
LEADERBOARD_SOURCE = ("nuScenes prediction leaderboard, test server, as compiled in the README of "
                      "github.com/sharmasushil/Online-Map-Uncertainty-; reported, not checked against the papers; "
                      "real nuScenes test split, not our data")
# Trajectron++'s own repository (StanfordASL/Trajectron-plus-plus issue #13) quotes a second set: the same
# MinADE_5 / MinADE_10, MissRate_2_5 0.70 but MissRate_2_10 0.57 (the compilation: 0.64), MinFDE_1 9.52 and,
# by its wording only probably, OffRoadRate 0.25.
TRAJECTRON_ISSUE = {"MinADE_5": 1.88, "MinADE_10": 1.51, "MissRate_2_5": 0.70, "MissRate_2_10": 0.57,
                    "MinFDE_1": 9.52, "OffRoadRate (probably)": 0.25}


def submissions(runs_dir: Path, split: str) -> list[dict]:
    """(label, K, submission) of every scored row in the runs folder, then the baselines."""
    runs_dir = Path(runs_dir)
    rows = []
    for rec_path in sorted(runs_dir.glob("*/row.json")):
        rec = read_json(rec_path, f"remove {rec_path.parent} to train the row again")
        if rec.get("table") not in CHALLENGE_TABLES or rec.get("split") != split:
            continue
        sub = rec_path.parent / f"predictions_{split}.json"
        if not sub.is_file():
            raise CapsprepError(f"{sub} is missing: rerun `capstrain tables` (it writes every row's submission)")
        rows.append({"key": rec["key"], "label": rec["label"], "table": rec["table"],
                     "modes": min(int(rec.get("modes", 1)), 25), "set_size": int(rec.get("modes", 1)), "path": sub})
    if not rows:
        raise CapsprepError(f"{runs_dir} has no finished table rows on {split}: run `capstrain tables` first")
    rows.sort(key=lambda r: (CHALLENGE_TABLES.index(r["table"]), r["modes"] > 1, r["key"]))
    for m, name in BASELINES.items():
        sub = runs_dir / "baselines" / f"predictions_{split}_{m}.json"
        if sub.is_file():
            rows.append({"key": m, "label": name, "table": "baseline", "modes": 1, "set_size": 1, "path": sub})
    return rows


def _cached(sub: Path) -> dict | None:
    m = metrics_path(sub)
    if m.is_file() and m.stat().st_mtime >= sub.stat().st_mtime:
        return read_json(m, f"remove {m} to score the submission again")
    return None


def run_challenge_table(dataroot, version: str, runs_dir, tables_dir, split: str, progress: bool = True,
                        scorer: Scorer | None = None) -> dict:
    """`scorer`: a devkit setup for this dataroot and split to reuse (one is made when a row needs scoring)."""
    rows = submissions(runs_dir, split)
    for r in rows:
        results = _cached(r["path"])
        if results is None:
            if scorer is None:
                if progress:
                    print("loading the devkit's metrics (rasterises every map for OffRoadRate) ...", flush=True)
                scorer = Scorer(dataroot, version, split)
            results = scorer.score(r["path"])["results"]
            if progress:
                print(f"scored {r['key']}", flush=True)
        r["metrics"] = dict(metrics_table(results))
    md = markdown(rows, split)
    tables_dir = Path(tables_dir)
    write_text(tables_dir / "challenge.md", md + "\n")
    doc = {"split": split, "config": "predict_2020_icra.json",
           "rows": [{**{k: v for k, v in r.items() if k != "path"}, "submission": str(r["path"])} for r in rows],
           "published": [{"label": label, "MinADE_1": a, "MinFDE_1": f, "source": SOURCE}
                         for label, (a, f) in PUBLISHED],
           "leaderboard": [{"label": label, **dict(zip(LEADERBOARD_COLUMNS, vals)), "source": LEADERBOARD_SOURCE}
                           for label, vals in LEADERBOARD]
           + [{"label": "Trajectron++ (its repository, issue #13)", **TRAJECTRON_ISSUE,
               "source": "StanfordASL/Trajectron-plus-plus issue #13"}]}
    write_text(tables_dir / "challenge.json", json.dumps(doc, indent=2))
    return {"rows": rows, "markdown": md, "paths": [tables_dir / "challenge.md", tables_dir / "challenge.json"]}


def markdown(rows: list[dict], split: str) -> str:
    head = "| model | K | " + " | ".join(COLUMNS) + " |"
    lines = [f"The prediction challenge's metrics (devkit `compute_metrics`, predict_2020_icra.json) on {split}", "",
             head, "|---|---|" + "---|" * len(COLUMNS)]
    for r in rows:
        k = f"{r['modes']}" + (f" of {r['set_size']:,}" if r["set_size"] > r["modes"] else "")
        lines.append(f"| {r['label']} | {k} | " + " | ".join(f"{r['metrics'][c]:.3f}" for c in COLUMNS) + " |")
    lines += ["", f"Published, real nuScenes ({SOURCE}); the other metrics are not in that source:", "",
              "| model | MinADE_1 | MinFDE_1 |", "|---|---|---|"]
    lines += [f"| {label} | {a:.2f} | {f:.2f} |" for label, (a, f) in PUBLISHED]
    lines += ["", f"Reported on the leaderboard ({LEADERBOARD_SOURCE}):", "",
              "| model | " + " | ".join(LEADERBOARD_COLUMNS) + " |", "|---|" + "---|" * len(LEADERBOARD_COLUMNS)]
    lines += [f"| {label} | " + " | ".join(f"{v:.2f}" for v in vals) + " |" for label, vals in LEADERBOARD]
    lines += ["", "Trajectron++'s own repository (StanfordASL/Trajectron-plus-plus issue #13) quotes "
              + ", ".join(f"{k} {v:.2f}" for k, v in TRAJECTRON_ISSUE.items())
              + ": MissRate_2_10 differs from the compilation's 0.64."]
    return "\n".join(lines)
