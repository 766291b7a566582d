"""What early stopping (`capstrain fit --patience P`) would have selected, replayed on runs' recorded epochs.

A run with patience is the same run cut short: the epochs before its stop are bit for bit the epochs of the run
without it (fit is deterministic per seed, and the stop only ends the loop, `fit.patience_spent`). So each
run's `metrics.jsonl` (one line an epoch, its selection ADE@6s) says, without training again, where patience
P would have stopped it and which epoch its best.pt would then hold. Epoch 0 is the start: the quick profile's
constant-velocity candidate, which no epoch may be worse than (an epoch is better only when strictly lower).

    python -m bench.patience results/real-default-s0.metrics.jsonl [...] [--patience 2,3,4] [--record FILE]

Per run and P: the stop (epochs run), the epoch its best.pt holds, and its selection ADE@6s against the whole
run's best (+0.000: the same checkpoint, so the same test score).
"""

from __future__ import annotations

import json
from pathlib import Path

import click

from capsprep.train.engine.fit import patience_spent


def replay(selection_ade: list[float], patience: int) -> tuple[int, int]:
    """(epochs run, best.pt's epoch) of a run whose epochs' selection ADE@6s were `selection_ade`, under
    `patience`; 0 is the start (the candidate before any epoch)."""
    best, best_epoch = float("inf"), 0
    for done, ade in enumerate(selection_ade):
        if patience_spent(patience, done, best_epoch):
            return done, best_epoch
        if ade < best:
            best, best_epoch = ade, done + 1
    return len(selection_ade), best_epoch


def _epochs(path: Path) -> list[float]:
    lines = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
    return [float(e["val_ade"][-1]) for e in sorted(lines, key=lambda e: e["epoch"])]


@click.command()
@click.argument("metrics", nargs=-1, required=True, type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--patience", "patiences", default="2,3,4", show_default=True,
              help="The patiences to replay, comma-separated.")
@click.option("--record", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write every run's replay as JSON here too.")
def main(metrics, patiences, record):
    ps = [int(p) for p in patiences.split(",")]
    if any(p < 1 for p in ps):
        raise click.BadParameter("each patience is >= 1", param_hint="--patience")
    out = {}
    for path in metrics:
        ade = _epochs(path)
        full = min(range(len(ade)), key=ade.__getitem__) + 1
        name = path.name.removesuffix(".metrics.jsonl")
        out[name] = {"epochs": len(ade), "best_epoch": full, "best_ade6": ade[full - 1], "patience": {}}
        cells = [f"{name:<32} best {full:>2}/{len(ade)}"]
        for p in ps:
            stop, best = replay(ade, p)
            loss = ade[best - 1] - ade[full - 1] if best else float("nan")  # nan: it kept the start
            out[name]["patience"][p] = {"stop": stop, "best_epoch": best, "ade6_over_full": loss}
            cells.append(f"P {p}: stop {stop:>2}, best {best:>2} ({loss:+.3f} m)")
        click.echo(" | ".join(cells))
    summary = {}
    for p in ps:
        runs = [r["patience"][p] for r in out.values()]
        changed = [r["ade6_over_full"] for r in runs if r["ade6_over_full"] != 0]  # nan (the start kept) counts
        summary[p] = {"runs": len(runs), "best_changed": len(changed),
                      "worst_ade6_over_full": max((x for x in changed if x == x), default=0.0),
                      "kept_the_start": sum(x != x for x in changed),
                      "epochs_run_pct": 100 * sum(r["stop"] for r in runs) / sum(r["epochs"] for r in out.values())}
        click.echo(f"P {p}: best.pt another epoch's in {len(changed)} of {len(runs)} runs (worst +"
                   f"{summary[p]['worst_ade6_over_full']:.3f} m selection ADE@6s), "
                   f"{summary[p]['epochs_run_pct']:.0f} % of the epochs run")
    if record is not None:
        record.write_text(json.dumps({"runs": out, "summary": summary}, indent=1) + "\n")


if __name__ == "__main__":
    main()
