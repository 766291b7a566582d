"""`capstrain tables`: the paper's Table I and our generalisation tables, one run folder per row.

Every row trains under one budget profile (same epochs, data, seed) and is scored on the test split
beside the devkit's constant-velocity-and-heading and physics-oracle baselines, on the same samples:
- Table I: Capsule_1, Capsule_rho, ResNet-50_1, ResNet-50_rho, states only, and the paper's own
  network ([ours] options off) so that a reader sees what those options buy;
- cross-map: train (and select the checkpoint) on one map's scenes, test on the other maps';
- low-data: train on a seeded 25 % of the training samples;
- Table II: the devkit's MTP (1 mode) and CoverNet (trajectory sets at epsilon = 8, 4, 2 m) on the
  devkit's raster (`capsprep input-representation`, `capsprep trajectory-sets`), beside Table I's capsule rows.

A row is done when its `row.json` is written (after training and scoring): a rerun skips done rows,
resumes an unfinished one at its last epoch, and trains the rest, so a killed run loses one epoch.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.store import layout
from capsprep.pipeline.store.atomic import write_text
from capsprep.pipeline.store.lock import output_lock
from capsprep.pipeline.store.readers import load_set, read_baselines, read_json
from capsprep.train.config import PROFILES, RuntimeConfig, TablesConfig, TrainConfig, config_from_dict
from capsprep.train.data.selection import dataset_splits
from capsprep.train.data.stream import load_split
from capsprep.train.engine.fit import fit
from capsprep.train.engine.inference import most_likely, targets_of
from capsprep.train.eval.report import plot_horizons, run_predictions
from capsprep.train.eval.submission import records, submission_path
from capsprep.train.metrics import HORIZONS_S, ade_fde
from capsprep.train.models.registry import get_model, parameter_counts, store_of, uses_trajectory_set

BASELINES = {"const_vel_heading": "Const. vel. & heading (devkit)", "physics_oracle": "Physics oracle (devkit)"}

# Dulian & Murray, Table I / II (ADE/FDE at 6 s, m): real nuScenes (prediction-challenge val), 70 epochs.
PAPER_6S = {"Capsule_1": (2.95, 7.25), "Capsule_rho": (2.74, 6.89), "ResNet-50_1": (2.93, 7.59),
            "ResNet-50_rho": (2.82, 7.12), "const_vel_heading": (4.28, 10.22), "physics_oracle": (3.50, 8.44),
            "MTP (1 mode)": (3.44, 8.28), "CoverNet, epsilon 8 m": (4.07, 8.89), "CoverNet, epsilon 4 m": (4.09, 9.34),
            "CoverNet, epsilon 2 m": (4.23, 9.74)}
# Table II's parameter counts (M) and CoverNet's set sizes on real nuScenes train.
PAPER_TABLE2 = {"MTP (1 mode)": "32.0 M", "CoverNet, epsilon 8 m": "32.0 M, 64 modes",
                "CoverNet, epsilon 4 m": "33.5 M, 415 modes", "CoverNet, epsilon 2 m": "40.9 M, 2,206 modes",
                "Capsule_rho": "1.2 M"}


@dataclass(frozen=True)
class Row:
    key: str  # its run folder's name
    label: str
    table: str  # "table1" | "cross_map" | "low_data"
    model: str = "capsule"
    maps_of: str = "last"
    paper_network: bool = False  # the paper's decoder and map code: our z norm and cv prior off
    frame: str = "global"  # [ours] "agent": heading-up chunks and agent-frame states (frame.py)
    decoder_init: str = "default"  # [ours] "zero": the untrained model is constant velocity
    train_maps: tuple[str, ...] = ()
    test_maps: tuple[str, ...] = ()  # () = every map of the test split
    train_fraction: float = 1.0
    epsilon: float = 0.0  # CoverNet's trajectory set (OUT/trajectory_sets/epsilon_<e>.pkl)
    modes: int = 1  # K trajectories with probabilities (capsule: [ours] modes.py; MTP: the devkit's)
    lr: float | None = None  # None: the profile's


def slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", text.lower()).strip("_")


def all_rows(maps: list[str], low_data_fraction: float = 0.25) -> list[Row]:
    """Every row, for a training split whose scenes lie on `maps` (sorted map names)."""
    rows = [Row("capsule_1", "Capsule_1", "table1"),
            Row("capsule_rho", "Capsule_rho", "table1", maps_of="all"),
            Row("resnet50_1", "ResNet-50_1", "table1", model="resnet50"),
            Row("resnet50_rho", "ResNet-50_rho", "table1", model="resnet50", maps_of="all"),
            Row("states", "States only", "table1", model="states"),
            Row("capsule_1_paper", "Capsule_1, paper's network (no [ours] z norm / cv prior)", "table1",
                paper_network=True),
            Row("capsule_1_agent", "Capsule_1, [ours] agent frame", "table1", frame="agent"),
            Row("capsule_1_zero", "Capsule_1, [ours] zero-initialised decoder", "table1", decoder_init="zero"),
            Row("capsule_1_agent_zero", "Capsule_1, [ours] agent frame + zero-initialised decoder", "table1",
                frame="agent", decoder_init="zero"),
            Row("states_agent_zero", "States only, [ours] agent frame + zero-initialised decoder", "table1",
                model="states", frame="agent", decoder_init="zero"),
            Row("mtp_1", "MTP (1 mode)", "table2", model="mtp"),
            # [ours] lr 1e-4: the devkit's CoverNet ends its head in a ReLU (nuscenes-devkit PR #758), and at the
            # profile's 1e-3 every logit went <= 0 within the first epoch (all gradients exactly 0 after it)
            *(Row(f"covernet_eps{e:g}", f"CoverNet, epsilon {e:g} m", "table2", model="covernet", epsilon=e,
                  lr=1e-4) for e in (8.0, 4.0, 2.0)),
            # the challenge table's multi-modal rows: the capsule model and MTP with the same K
            *(Row(f"capsule_1_k{k}", f"Capsule_1, [ours] {k} modes", "challenge", modes=k) for k in (5, 10)),
            *(Row(f"mtp_{k}", f"MTP ({k} modes)", "challenge", model="mtp", modes=k) for k in (5, 10))]
    # (key suffix, label, model options) of the rows the generalisation tables repeat
    variants = (("capsule", "Capsule_1", {}), ("states", "States only", {"model": "states"}),
                ("capsule_agent", "Capsule_1, agent frame", {"frame": "agent"}),
                ("capsule_zero", "Capsule_1, zero-initialised decoder", {"decoder_init": "zero"}),
                ("capsule_agent_zero", "Capsule_1, agent frame + zero-init decoder",
                 {"frame": "agent", "decoder_init": "zero"}),
                ("states_agent_zero", "States only, agent frame + zero-init decoder",
                 {"model": "states", "frame": "agent", "decoder_init": "zero"}))
    if len(maps) > 1:
        for m in maps:
            rest = tuple(x for x in maps if x != m)
            for suffix, name, opts in variants:
                rows.append(Row(f"cross_{slug(m)}_{suffix}", f"{name}: {m} -> {', '.join(rest)}", "cross_map",
                                train_maps=(m,), test_maps=rest, **opts))
    pct = int(round(100 * low_data_fraction))
    for suffix, name, opts in variants:
        rows.append(Row(f"low{pct}_{suffix}", f"{name}, {pct} % of the training samples", "low_data",
                        train_fraction=low_data_fraction, **opts))
    return rows


def row_config(row: Row, cfg: TablesConfig, out=None):
    """The row's TrainConfig: the profile's, with the row's model, maps, data share and the tables' seed.
    MTP and CoverNet take the devkit's heading-up raster, which the profiles' augmentation would not turn."""
    base = PROFILES[cfg.profile]
    model = dataclasses.replace(base.model, name=row.model, maps_of=row.maps_of, frame=row.frame,
                                decoder_init=row.decoder_init, modes=row.modes)
    if row.paper_network:
        model = dataclasses.replace(model, z_norm="none", prior="none")
    if uses_trajectory_set(model):
        path = layout.trajectory_set(out, row.epsilon)
        model = dataclasses.replace(model, trajectory_set=str(path.resolve()), epsilon=row.epsilon,
                                    modes=len(load_set(path, model.future_steps)))
    changes = {"epochs": cfg.epochs, "max_train_samples": cfg.max_train_samples,
               "max_val_samples": cfg.max_val_samples, "lr": row.lr}
    if store_of(model) == "raster":
        changes["augment"] = False
    return dataclasses.replace(base, model=model, seed=cfg.seed, train_fraction=row.train_fraction,
                               train_maps=row.train_maps, **{k: v for k, v in changes.items() if v is not None})


def score(pred: np.ndarray, true: np.ndarray) -> dict:
    ade, fde = ade_fde(pred, true)
    return {"ade": [round(float(x), 4) for x in ade], "fde": [round(float(x), 4) for x in fde]}


def run_row(out, runs_dir: Path, row: Row, cfg: TablesConfig, progress: bool = True,
            runtime: RuntimeConfig = RuntimeConfig()) -> dict:
    """Train (or resume) the row's run, score it on the test split; returns and writes its row.json."""
    run_dir = runs_dir / row.key
    train_cfg = row_config(row, cfg, out)
    done = run_dir / "row.json"
    if done.is_file():
        rec = read_json(done, f"remove {run_dir} to train the row again")
        if _recipe(config_from_dict(rec["config"])) == _recipe(train_cfg):  # newer fields take their defaults
            if row.table in CHALLENGE_TABLES:
                write_submissions(out, runs_dir, row, rec["split"], device=runtime.device)
            return rec
        raise CapsprepError(f"{run_dir} holds a row trained with another config: remove it, or use "
                            "another --runs-dir")
    resume = (run_dir / "last.pt").is_file()  # a finished run resumes into no epochs at all
    if progress:
        print(f"row {row.key}: {row.label}" + (" (resuming)" if resume else ""), flush=True)
    fit(out, run_dir, train_cfg, resume=resume, progress=progress, runtime=runtime)
    # One pass over the test split gives the scores, the all-modes minADE and the submission.
    split, data, trained, test_rows, (trajs, probs, best) = run_predictions(out, run_dir, cfg.split, modes=True,
                                                                            min_ade=True, device=runtime.device)
    rows, pred = test_rows, most_likely(trajs, probs)
    if row.test_maps:
        keep = np.isin(data.index.map_name.to_numpy()[rows], list(row.test_maps))
        rows, pred, best = rows[keep], pred[keep], best[keep]
        if len(rows) == 0:
            raise CapsprepError(f"{split} has no samples on {', '.join(row.test_maps)}")
    true = targets_of(data, rows)
    base = read_baselines(out, split, data.attrs["store_id"])
    log = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line.strip()]
    counts = parameter_counts(get_model(trained.model))
    rec = {"key": row.key, "label": row.label, "table": row.table, "model": row.model, "maps_of": row.maps_of,
           "config": _as_json(train_cfg), "split": split,
           "test_maps": list(row.test_maps), "n": int(len(rows)),
           "rows_hash": hashlib.sha1(np.ascontiguousarray(rows, np.int64).tobytes()).hexdigest()[:16],
           "params": counts, "train_samples": int(log[-1]["train_samples"]) if log else 0,
           "train_seconds": round(sum(r["seconds"] for r in log), 1),
           "train_samples_per_s": round(float(np.mean([r["train_samples_per_s"] for r in log])), 1) if log else 0.0,
           "epochs": len(log), **score(pred, true), "min_ade_6s": round(float(best.mean()), 4),
           "modes": trained.model.modes, "baselines": {m: score(base[m][rows], true) for m in BASELINES}}
    if row.table in CHALLENGE_TABLES:
        write_submissions(out, runs_dir, row, split, (data, test_rows, trajs, probs))
    write_text(done, json.dumps(rec, indent=2))
    return rec


CHALLENGE_TABLES = ("table1", "table2", "challenge")  # the rows `capstrain challenge-table` scores


def write_submissions(out, runs_dir: Path, row: Row, split: str, predictions: tuple | None = None,
                      device: str = "auto") -> None:
    """The row's challenge submission (RUN/predictions_<split>.json, up to 25 modes), and the physics
    baselines' once (RUNS/baselines/), unless already written. `predictions`: (data, rows, trajectories,
    probabilities) of the row's model on the split, when the caller has them (else they are made)."""
    path = submission_path(runs_dir / row.key, split)
    base_dir = runs_dir / "baselines"
    if path.is_file() and all(submission_path(base_dir, split, m).is_file() for m in BASELINES):
        return
    if predictions is None:
        _, data, _, rows, (trajs, probs) = run_predictions(out, runs_dir / row.key, split, modes=True, device=device)
    else:
        data, rows, trajs, probs = predictions
    write_text(path, json.dumps(records(data.index, rows, trajs, probs)))
    for m, p in read_baselines(out, split, data.attrs["store_id"]).items():
        if not submission_path(base_dir, split, m).is_file():
            write_text(submission_path(base_dir, split, m), json.dumps(records(data.index, rows, p[rows])))


def _as_json(cfg) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def _recipe(cfg: TrainConfig) -> dict:
    return json.loads(json.dumps(cfg.recipe()))


def _cells(r: dict) -> str:
    return " | ".join(f"{a:.2f}/{f:.2f}" for a, f in zip(r["ade"], r["fde"]))


def worse_than_cv(rec: dict) -> list[str]:
    """Horizons where the row's ADE or FDE is above constant velocity's on the same samples."""
    cv = rec["baselines"]["const_vel_heading"]
    return [f"{'ADE' if k == 'ade' else 'FDE'}@{t}s" for k in ("ade", "fde")
            for t, a, c in zip(HORIZONS_S, rec[k], cv[k]) if a > c]


def table_markdown(recs: list[dict], title: str) -> str:
    """One table: the rows, then the two baselines on the same samples, then the comparison with CV."""
    first = recs[0]
    head = "| model | " + " | ".join(f"{t} s" for t in HORIZONS_S)
    table1 = first["table"] == "table1"
    cols = " | backbone params | total params | train time | samples/s | paper @6 s (real nuScenes) |" if table1 \
        else " | test samples | train samples | train time |"
    lines = [f"{title}: ADE/FDE (m) on {first['split']}", "", head + cols,
             "|---|" + "---|" * (len(HORIZONS_S) + (5 if table1 else 3))]
    for r in recs:
        if table1:
            paper = PAPER_6S.get(r["label"])
            extra = (f" | {r['params']['backbone']:,} | {r['params']['total']:,} | {r['train_seconds'] / 60:.1f} min | "
                     f"{r['train_samples_per_s']:.0f} | {f'{paper[0]:.2f}/{paper[1]:.2f}' if paper else '–'} |")
        else:
            extra = f" | {r['n']:,} | {r['train_samples']:,} | {r['train_seconds'] / 60:.1f} min |"
        lines.append(f"| {r['label']} | {_cells(r)}{extra}")
    # Baselines once per distinct test set (cross-map rows test on different maps).
    seen = set()
    for r in recs:
        if (r["rows_hash"], r["n"]) in seen:
            continue
        seen.add((r["rows_hash"], r["n"]))
        where = f" on {', '.join(r['test_maps'])}" if r["test_maps"] else ""
        for m, name in BASELINES.items():
            paper = PAPER_6S.get(m)
            extra = (f" | – | – | – | – | {f'{paper[0]:.2f}/{paper[1]:.2f}' if paper else '–'} |" if table1
                     else f" | {r['n']:,} | – | – |")
            lines.append(f"| {name}{where} | {_cells(r['baselines'][m])}{extra}")
    return "\n".join([*lines, "", *_cv_bullets(recs)])


def _cv_bullets(recs: list[dict]) -> list[str]:
    """One line per row: at or below constant velocity everywhere, or where it is above."""
    return [f"- {r['label']}: " + ("above constant velocity at " + ", ".join(worse_than_cv(r)) if worse_than_cv(r)
                                   else "at or below constant velocity at every horizon") for r in recs]


def table2_markdown(recs: list[dict], title: str) -> str:
    """Table II: the capsule rows, MTP and CoverNet, then the baselines, all on the same samples."""
    first = recs[0]
    lines = [f"{title}: ADE/FDE (m) on {first['split']}, each model's most probable trajectory", "",
             "| model | " + " | ".join(f"{t} s" for t in HORIZONS_S) + " | minADE@6s, all modes | modes | params | "
             "train time | samples/s | paper @6 s (real nuScenes) | paper params |",
             "|---|" + "---|" * (len(HORIZONS_S) + 7)]
    for r in recs:
        paper = PAPER_6S.get(r["label"])
        lines.append(f"| {r['label']} | {_cells(r)} | {r.get('min_ade_6s', r['ade'][-1]):.2f} | "
                     f"{r.get('modes', 1):,} | {r['params']['total']:,} | {r['train_seconds'] / 60:.1f} min | "
                     f"{r['train_samples_per_s']:.0f} | {f'{paper[0]:.2f}/{paper[1]:.2f}' if paper else '–'} | "
                     f"{PAPER_TABLE2.get(r['label'], '–')} |")
    for m, name in BASELINES.items():
        paper = PAPER_6S[m]
        lines.append(f"| {name} | {_cells(first['baselines'][m])} | – | 1 | – | – | – | "
                     f"{paper[0]:.2f}/{paper[1]:.2f} | – |")
    return "\n".join([*lines, "", *_cv_bullets(recs)])


TITLES = {"table1": "Table I (backbones, map of the current step vs every step, states only)",
          "cross_map": "Cross-map (train on one map's scenes, test on the other maps')",
          "low_data": "Low data (a seeded share of the training samples)",
          "table2": "Table II (the devkit's MTP and CoverNet on its own raster, beside the capsule model)",
          "challenge": "Multi-modal rows (scored by `capstrain challenge-table`)"}


def write_tables(recs: list[dict], tables_dir: Path, profile: str) -> dict[str, Path]:
    tables_dir = Path(tables_dir)
    written = {}
    for table, title in TITLES.items():
        group = [r for r in recs if r["table"] == table]
        if not group or table == "challenge":  # its table is challenge_table.py's (the devkit's metrics need the maps)
            continue
        if table == "table2":  # beside the capsule rows of Table I
            group = [r for r in recs if r["key"] in ("capsule_1", "capsule_rho")] + group
        if table in ("table1", "table2") and len({(r["rows_hash"], r["n"]) for r in group}) != 1:
            raise CapsprepError(f"{title}'s rows were scored on different samples: rerun them on the same outputs")
        md = (table2_markdown if table == "table2" else table_markdown)(group, f"{title}, profile {profile}")
        write_text(tables_dir / f"{table}.md", md + "\n")
        write_text(tables_dir / f"{table}.json", json.dumps({"profile": profile, "rows": group}, indent=2))
        written[table] = tables_dir / f"{table}.md"
        if table == "table1":
            curves = {r["label"]: r for r in group}
            curves.update({BASELINES[m]: group[0]["baselines"][m] for m in BASELINES})
            plot_horizons(curves, tables_dir / "table1.png")
    return written


def run_tables(out, runs_dir, tables_dir, cfg: TablesConfig | None = None, progress: bool = True,
               runtime: RuntimeConfig = RuntimeConfig()) -> dict:
    cfg = cfg or TablesConfig()
    runs_dir = Path(runs_dir)
    split = cfg.split or dataset_splits(out).test
    cfg = dataclasses.replace(cfg, split=split)
    train_split = row_config(Row("probe", "", "table1"), cfg).train_split or dataset_splits(out).train
    data = load_split(out, train_split)
    maps = sorted(set(data.index.map_name.to_numpy()[data.rows].tolist()))
    rows = all_rows(maps, cfg.low_data_fraction)
    if cfg.rows:
        unknown = sorted(set(cfg.rows) - {r.key for r in rows})
        if unknown:
            raise CapsprepError(f"unknown row(s) {', '.join(unknown)}; rows: {', '.join(r.key for r in rows)}")
        rows = [r for r in rows if r.key in cfg.rows]
    with output_lock(runs_dir, "tables"):  # two runs would train the same rows into the same folders
        recs = [run_row(out, runs_dir, r, cfg, progress, runtime) for r in rows]
    written = write_tables(recs, tables_dir, cfg.profile)
    return {"rows": recs, "written": written}
