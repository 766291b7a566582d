"""Which layers pay: the chosen quick recipe trained on stores of other layer sets, beside its states-only twin.

Each layer set gets its own OUT (the tracks and states are shared: they do not depend on the layers), is
rendered for every split (its time and disk measured), and is trained and scored by `bench.ablate`'s runner
(`capstrain fit` then `capstrain eval` on the test split; a finished run is skipped, so a rerun resumes).

    python -m bench.layers --dataroot $D/interaction-dev --work /tmp/layers --seeds 0,1
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import click

from bench.ablate import CHOSEN, flags, run_variant, slug

PAPER = "road_segment,drivable_area,lane,walkway,agent"
SETS = {  # name -> --layers
    "paper's five": PAPER,
    "+ ped_crossing, stop_line": "road_segment,drivable_area,lane,walkway,ped_crossing,stop_line,agent",
    "+ lane_divider, road_divider": "road_segment,drivable_area,lane,walkway,lane_divider,road_divider,agent",
    "- road_segment": "drivable_area,lane,walkway,agent",
    "- drivable_area": "road_segment,lane,walkway,agent",
    "- lane": "road_segment,drivable_area,walkway,agent",
    "- walkway": "road_segment,drivable_area,lane,agent",
    "lane centre lines for lanes": "road_segment,drivable_area,lane_centerline,walkway,agent",
    # the control of the 7-layer rows: two more channels that hold nothing on the drone set (7 channels, no map)
    "+ road_block, carpark_area": "road_segment,drivable_area,lane,walkway,road_block,carpark_area,agent",
}
SPLITS = ("train", "train_val", "val")


def capsprep(*args) -> str:
    r = subprocess.run([str(Path(sys.executable).parent / "capsprep"), *args], capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"capsprep {' '.join(args)} failed: {r.stderr.strip()}")
    return r.stdout


def prepare(dataroot: Path, work: Path, version: str) -> dict:
    """Tracks and states once, then each layer set's store: {name: (OUT, render seconds, bytes of train)}."""
    base = work / "tables"
    for split in SPLITS:
        capsprep("tracks", "--split", split, "--dataroot", str(dataroot), "--version", version, "--out", str(base))
    for split in SPLITS:
        capsprep("states", "--split", split, "--dataroot", str(dataroot), "--version", version, "--out", str(base))
    known = json.loads((work / "stores.json").read_text()) if (work / "stores.json").is_file() else {}
    stores = {}
    for name, layer_list in SETS.items():
        out = work / slug(name)
        for part in ("tracks", "states", "dataset.json"):
            src, dst = base / part, out / part
            if not dst.exists():
                out.mkdir(parents=True, exist_ok=True)
                (shutil.copytree if src.is_dir() else shutil.copy2)(src, dst)
        t0, cost = time.perf_counter(), {}
        for split in SPLITS:
            line = capsprep("render", "--split", split, "--layers", layer_list, "--dataroot", str(dataroot),
                            "--version", version, "--out", str(out)).strip().splitlines()[-1]
            cost[split] = line
        seconds = time.perf_counter() - t0
        if name in known and all("up to date" in line for line in cost.values()):
            stores[name] = known[name]  # rendered by an earlier run: its cost is that run's
            continue
        capsprep("baselines", "--split", "val", "--dataroot", str(dataroot), "--version", version, "--out", str(out))
        grp_bytes = sum(f.stat().st_size for f in (out / "render" / "train.zarr").rglob("*") if f.is_file())
        stores[name] = {"out": str(out), "render_s": seconds, "train_bytes": grp_bytes, "lines": cost}
    return stores


def _mean(runs: list[dict], model: str) -> dict:
    return {k: [sum(r[model][k][i] for r in runs) / len(runs) for i in range(6)] for k in ("ade", "fde")}


def table(stores: dict, results: dict, states: list[dict]) -> str:
    from capsprep.train.eval.report import yardstick

    paper_s, paper_b = stores["paper's five"]["render_s"], stores["paper's five"]["train_bytes"]
    lines = ["| layers | seeds | ADE/FDE 1 s | ADE/FDE 6 s | per seed ADE/FDE 6 s | ADE@6s / CV | map gain FDE@6s "
             "| render (3 splits) | disk (train) |", "|---|---|---|---|---|---|---|---|---|"]
    for name, runs in results.items():
        if not runs:
            continue
        key = next(k for k in runs[0] if k not in ("const_vel_heading", "physics_oracle"))
        mean = {m: _mean(runs, m) for m in (key, "const_vel_heading", "physics_oracle")}
        mean["states"] = _mean(states, "states")
        y = yardstick(mean, key, "states")
        m, st = mean[key], stores[name]
        per = ", ".join(f"{r[key]['ade'][5]:.2f}/{r[key]['fde'][5]:.2f}" for r in runs)
        lines.append(f"| {name} (`{SETS[name]}`) | {len(runs)} | {m['ade'][0]:.2f}/{m['fde'][0]:.2f} | "
                     f"{m['ade'][5]:.2f}/{m['fde'][5]:.2f} | {per} | {y['ade6_cv']:.3f} | "
                     f"{100 * y['map_gain_fde6']:+.1f} % | {st['render_s']:.0f} s ({st['render_s'] / paper_s:.2f}x) | "
                     f"{st['train_bytes'] / 1e6:.1f} MB ({st['train_bytes'] / paper_b:.2f}x) |")
    s = _mean(states, "states")
    lines.append(f"| states only | {len(states)} | {s['ade'][0]:.2f}/{s['fde'][0]:.2f} | {s['ade'][5]:.2f}/"
                 f"{s['fde'][5]:.2f} | " + ", ".join(f"{r['states']['ade'][5]:.2f}/{r['states']['fde'][5]:.2f}"
                                                     for r in states) + " | | | | |")
    return "\n".join(lines)


@click.command()
@click.option("--dataroot", type=click.Path(path_type=Path, exists=True), required=True)
@click.option("--version", default="v1.0-trainval", show_default=True)
@click.option("--work", type=click.Path(path_type=Path), required=True, help="A new folder of this bench's own.")
@click.option("--epochs", type=int, default=4, show_default=True)
@click.option("--milestones", default="3", show_default=True)
@click.option("--seeds", default="0,1", show_default=True)
@click.option("--parallel", type=int, default=2, show_default=True)
@click.option("--only", default="", help="Comma list of set slugs (e.g. ped-crossing-stop-line) to run beside "
              "the paper's five (the yardstick); all when empty.")
@click.option("--report-only", is_flag=True, help="Only the table, of the runs finished so far (nothing is run).")
def main(dataroot: Path, version: str, work: Path, epochs: int, milestones: str, seeds: str, parallel: int,
         only: str, report_only: bool) -> None:
    if only:
        unknown = set(only.split(",")) - {slug(n) for n in SETS}
        if unknown:
            raise SystemExit(f"--only: no set {', '.join(sorted(unknown))} (sets: {', '.join(map(slug, SETS))})")
        for name in [n for n in SETS if slug(n) not in {*only.split(","), slug("paper's five")}]:
            del SETS[name]
    if report_only:
        stores = json.loads((work / "stores.json").read_text())
        results = {n: [json.loads(p.read_text()) for s in seeds.split(",")
                       if (p := work / "runs" / f"{slug(n)}-s{s}" / "results.json").is_file()] for n in SETS}
        states = [json.loads(p.read_text()) for s in seeds.split(",")
                  if (p := work / "runs" / f"states-s{s}" / "results.json").is_file()]
        print(table(stores, results, states))
        return
    stores = prepare(dataroot, work, version)
    (work / "stores.json").write_text(json.dumps(stores, indent=1))
    bin_dir, budget = Path(sys.executable).parent, ("--epochs", str(epochs), "--milestones", milestones)
    chosen = flags(CHOSEN)
    jobs = [(name, int(s)) for s in seeds.split(",") for name in ("states", *SETS)]
    with ThreadPoolExecutor(parallel) as pool:
        futs = {}
        for name, seed in jobs:
            out = Path(stores["paper's five" if name == "states" else name]["out"])
            fit_flags = ("--model", "states", *chosen) if name == "states" else chosen
            futs[name, seed] = pool.submit(run_variant, bin_dir, work / "runs" / f"{slug(name)}-s{seed}", fit_flags,
                                           budget, seed, out)
        results: dict = {n: [] for n in SETS}
        states = []
        for (name, _), fut in futs.items():
            r = fut.result()
            if r is not None:
                (states if name == "states" else results[name]).append(r)
    text = (f"Layers, the chosen quick recipe at {epochs} epochs (milestones {milestones}), seeds {seeds}, on "
            f"{dataroot.name}\n\n{table(stores, results, states)}\n")
    (work / "layers.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
