"""`make ablate`: every [ours] default of the quick profile switched on and off, on any dataroot.

Each variant is `capstrain fit` (the quick profile at a short budget, plus the variant's flags) then
`capstrain eval` on the test split beside the physics baselines; a finished run (its results.json)
is skipped, so a rerun resumes. Variants run two at a time, one thread each (2 cores: 52 samples/s
together against 46 for one process with two threads). The table gives each variant's ADE / FDE at
1 s and 6 s, its ratios to constant velocity and to the physics oracle, and the map's gain over the
states-only run of the same recipe.

    python -m bench.ablate --runs-dir runs/DATASET/ablate --epochs 5 --milestones 4 --seeds 0
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import click

# name -> fit flags. Every variant sets every [ours] knob it is about explicitly, so that a variant means the
# same run whatever the quick profile's defaults are today (they changed, issue 23: "before" is the profile that
# was chosen on the embedded data). "states:" variants are the same recipe without a map.
BEFORE = {"frame": "global", "decoder_init": "default", "augment": "d4", "z_norm": "batch", "prior": "cv"}
CHOSEN = {"frame": "agent", "decoder_init": "zero", "augment": None, "z_norm": "batch", "prior": "cv"}


def flags(knobs: dict, **changes) -> tuple[str, ...]:
    """The fit flags of a knob setting (augment: a group name, or None for --no-augment)."""
    out: list[str] = []
    for knob, value in {**knobs, **changes}.items():
        if knob == "augment":
            out += ["--no-augment"] if value is None else ["--augment", "--augment-group", value]
        else:
            out += ["--" + knob.replace("_", "-"), str(value)]
    return tuple(out)


VARIANTS: dict[str, tuple[str, ...]] = {
    "states: quick before (global, d4 aug, z batch, cv prior)": ("--model", "states", *flags(BEFORE)),
    "states: plain (no aug, no z-norm, no prior)": ("--model", "states", *flags(BEFORE, augment=None, z_norm="none",
                                                                                  prior="none")),
    "states: agent + zero decoder, no aug (chosen)": ("--model", "states", *flags(CHOSEN)),
    "states: agent + zero decoder, d4 aug": ("--model", "states", *flags(CHOSEN, augment="d4")),
    "quick before (global, d4 aug, z batch, cv prior)": flags(BEFORE),
    "plain (no aug, no z-norm, no prior)": flags(BEFORE, augment=None, z_norm="none", prior="none"),
    "agent + zero decoder, no aug (chosen)": flags(CHOSEN),
    "no aug": flags(BEFORE, augment=None),
    "agent + zero decoder, d4 aug": flags(CHOSEN, augment="d4"),
    "rotations aug": flags(BEFORE, augment="rotations"),
    "chosen, no z-norm": flags(CHOSEN, z_norm="none"),
    "chosen, no prior": flags(CHOSEN, prior="none"),
    "chosen, routing outputs": flags(CHOSEN, routing="outputs"),
    "chosen, encoder lr x0.3": flags(CHOSEN, encoder_lr_scale=0.3),
    "chosen, lr 5e-4": flags(CHOSEN, lr="5e-4"),
    "zero decoder, global frame, no aug": flags(CHOSEN, frame="global"),
    "agent frame, default decoder, no aug": flags(CHOSEN, decoder_init="default"),
    "chosen, Capsule_rho (the maps of all 5 steps)": flags(CHOSEN, maps_of="all"),
    "chosen, map dropout 0.5": flags(CHOSEN, map_dropout=0.5),
    # the early swing of the map runs' validation (issue 37): a floor on the code's batch std, a slower encoder
    "chosen, z floor 0.01": flags(CHOSEN, z_floor=0.01),
    "chosen, z floor 0.03": flags(CHOSEN, z_floor=0.03),
}


def slug(name: str) -> str:
    return "".join(c if c.isalnum() else "-" for c in name.lower()).strip("-").replace("--", "-")


def run_variant(bin_dir: Path, run_dir: Path, fit_flags: tuple[str, ...], budget: tuple[str, ...], seed: int,
                out: Path | None, evaluate: bool = True) -> dict | None:
    """Fit (resumed where it stopped), then evaluate unless `evaluate` is False: the run's results, or None."""
    results = run_dir / "results.json"
    if not results.exists():
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        if out is not None:
            env["CAPSPREP_OUT"] = str(out)
        resume = ("--resume",) if (run_dir / "last.pt").exists() else ()
        log = run_dir.parent / f"{run_dir.name}.log"
        run_dir.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "a") as f:
            rc = subprocess.call([str(bin_dir / "capstrain"), "fit", "--profile", "quick", "--run-dir", str(run_dir),
                                  "--seed", str(seed), *budget, *fit_flags, *resume],
                                 stdout=f, stderr=subprocess.STDOUT, env=env)
            if rc == 0 and not evaluate:
                return None
            if rc == 0:
                rc = subprocess.call([str(bin_dir / "capstrain"), "eval", "--run-dir", str(run_dir)],
                                     stdout=f, stderr=subprocess.STDOUT, env=env)
        if rc != 0:
            print(f"ablate: {run_dir.name} failed (exit {rc}), see {log}", file=sys.stderr)
            return None
    return json.loads(results.read_text())


def _mean(runs: list[dict], model: str) -> dict[str, list[float]]:
    """One model's ADE and FDE at 1-6 s, averaged over the runs (seeds) of a variant."""
    return {k: [sum(r[model][k][i] for r in runs) / len(runs) for i in range(6)] for k in ("ade", "fde")}


def table(rows: dict) -> str:
    """One line per variant (mean over its seeds), the map's gain against the states run of the same recipe."""
    from capsprep.train.eval.report import yardstick

    lines = ["| variant | seeds | ADE/FDE 1 s | ADE/FDE 6 s | ADE@6s / CV | ADE@6s / oracle | worst ADE / CV, 1-6 s "
             "| map gain FDE@6s |", "|---|---|---|---|---|---|---|---|"]
    for name, per_seed in rows.items():
        if not per_seed:
            continue
        key = "states" if name.startswith("states:") else next(k for k in per_seed[0] if k not in (
            "const_vel_heading", "physics_oracle"))
        mean = {m: _mean(per_seed, m) for m in (key, "const_vel_heading", "physics_oracle")}
        twin = rows.get("states: " + name) if not name.startswith("states:") else None
        if twin:
            mean["states"] = _mean(twin, "states")
        y = yardstick(mean, key, "states" if twin else None)
        m = mean[key]
        gain = f"{100 * y['map_gain_fde6']:+.1f} %" if "map_gain_fde6" in y else "–"
        lines.append(f"| {name} | {len(per_seed)} | {m['ade'][0]:.2f}/{m['fde'][0]:.2f} | {m['ade'][5]:.2f}/"
                     f"{m['fde'][5]:.2f} | {y['ade6_cv']:.3f} | {y['ade6_oracle']:.3f} | {y['worst_ade_cv']:.2f} "
                     f"| {gain} |")
    return "\n".join(lines)


@click.command()
@click.option("--runs-dir", type=click.Path(path_type=Path), required=True)
@click.option("--epochs", type=int, default=5, show_default=True)
@click.option("--milestones", default="4", show_default=True)
@click.option("--seeds", default="0", show_default=True, help="Comma-separated seeds.")
@click.option("--only", multiple=True, help="Variant names, in the order to run them (default: all).")
@click.option("--extra", multiple=True,
              help="NAME=OUT=flag,flag,...: a variant on another store (e.g. a wider window).")
@click.option("--parallel", type=int, default=2, show_default=True)
def main(runs_dir: Path, epochs: int, milestones: str, seeds: str, only: tuple[str, ...], extra: tuple[str, ...],
         parallel: int) -> None:
    bin_dir = Path(sys.executable).parent
    budget = ("--epochs", str(epochs), "--milestones", milestones)
    known = {n: (f, None) for n, f in VARIANTS.items()}
    for e in extra:
        name, out, extra_flags = e.split("=", 2)
        known[name] = (tuple(x for x in extra_flags.split(",") if x), Path(out))
    unknown = [n for n in only if n not in known]
    if unknown:
        raise click.BadParameter(f"unknown variants {unknown}; known: {list(known)}", param_hint="--only")
    variants = {n: known[n] for n in (only or known)}  # --only's order is the run order
    jobs = [(n, int(s)) for n in variants for s in seeds.split(",")]
    with ThreadPoolExecutor(parallel) as pool:
        futs = {job: pool.submit(run_variant, bin_dir, runs_dir / f"{slug(job[0])}-s{job[1]}", variants[job[0]][0],
                                 budget, job[1], variants[job[0]][1]) for job in jobs}
        rows: dict = {n: [] for n in variants}
        for (n, _), fut in futs.items():
            r = fut.result()
            if r is not None:
                rows[n].append(r)
    text = f"Ablation, quick profile at {epochs} epochs (milestones {milestones}), seeds {seeds}\n\n{table(rows)}\n"
    (runs_dir / "ablation.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
