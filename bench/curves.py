"""Validation curves of finished runs side by side: the selection split's ADE@6s each epoch (epoch 0: where the
run starts, constant velocity for the quick profile), one line per run, from each run's metrics.jsonl.

    python -m bench.curves --run "before, seed 0=/tmp/layers/runs/paper-s-five-s0" --run "after=..." \\
        --start 4.86 --out docs/swing.png
"""

from __future__ import annotations

import json
from pathlib import Path

import click

from capsprep.pipeline.options import finite_float


def curve(run_dir: Path) -> list[float]:
    """ADE@6s on the selection split after each epoch."""
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    return [json.loads(x)["val_ade"][-1] for x in lines if x.strip()]


@click.command()
@click.option("--run", "runs", multiple=True, required=True, help="LABEL=RUN_DIR (repeatable).")
@click.option("--start", type=finite_float(), default=None, help="ADE@6s at epoch 0 (where every run starts).")
@click.option("--title", default="validation ADE@6s per epoch")
@click.option("--out", type=click.Path(path_type=Path), required=True)
def main(runs: tuple[str, ...], start: float | None, title: str, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, ax = plt.subplots(figsize=(7, 4))
    for spec in runs:
        label, _, path = spec.partition("=")
        ys = curve(Path(path))
        xs = list(range(1, len(ys) + 1))
        if start is not None:
            xs, ys = [0, *xs], [start, *ys]
        style = "--" if "before" in label else ("-" if "after" in label else ":")
        ax.plot(xs, ys, style, marker="o", label=label)
        print(f"{label}: " + ", ".join(f"{y:.2f}" for y in ys))
    ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    ax.set_xlabel("epoch")
    ax.set_ylabel("ADE@6s (m)")
    ax.set_title(title)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
