"""How hard a dataset's futures are to predict from the states alone: turns, speed changes, lateral shifts.

Per split of an OUT's tracks (what `capsprep tracks` wrote), the share of its entries whose agent still moves
at the end of its future (at least MOVING_MPS over the last second) and is:
- **turning**: the heading of that last second's motion differs from the current heading (the annotation's
  yaw) by more than TURN_DEG. Issue 45's measure: 29 % of the real recordings' train and val, 22 % of the
  embedded train and 12 % of its val when it was filed;
- **speed change**: the speed over the last second differs from the current one (over the last observed
  half second) by more than SPEED_CHANGE_MPS;
- **lateral shift**: the end point lies more than LATERAL_M to the side of the current heading's line while
  the heading changed by less than 15 degrees: a lane change or a merge, by its shape (a long gentle curve
  counts too).

    python -m bench.traffic --out data/processed [--out OUT ...] [--record results/traffic.json]
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import click
import numpy as np

TURN_DEG = 30.0
MOVING_MPS = 1.0
SPEED_CHANGE_MPS = 3.0
LATERAL_M = 2.5
STRAIGHT_DEG = 15.0
SPLITS = ("train", "train_val", "val")


@dataclass(frozen=True)
class Shares:
    entries: int
    moving: int  # still moving at the end of the future (the shares below are of all the entries)
    turning: float
    speed_change: float
    lateral_shift: float


def _angle(a: np.ndarray) -> np.ndarray:
    """Wrapped to (-pi, pi]."""
    return np.angle(np.exp(1j * a))


def shares(past_xy: np.ndarray, past_t_us: np.ndarray, past_yaw: np.ndarray, future_xy: np.ndarray,
           future_t_us: np.ndarray) -> Shares:
    """The shares of one split's entries. Arrays as the tracks table holds them: past [N, T(, 2)] oldest first
    (the current step last), future [N, F(, 2)] at 2 Hz."""
    end = future_xy[:, -1] - future_xy[:, -3]  # the last second of the future (two 0.5-s steps)
    end_s = (future_t_us[:, -1] - future_t_us[:, -3]) / 1e6
    now_s = (past_t_us[:, -1] - past_t_us[:, -2]) / 1e6
    with np.errstate(divide="ignore", invalid="ignore"):
        v_end = np.linalg.norm(end, axis=1) / end_s
        # a history of one step is edge-padded (dt 0): no current speed, so no speed change is told for it
        v_now = np.where(now_s > 0, np.linalg.norm(past_xy[:, -1] - past_xy[:, -2], axis=1) / now_s, np.nan)
    moving = np.isfinite(v_end) & (v_end >= MOVING_MPS)
    heading = past_yaw[:, -1]
    turn = np.abs(_angle(np.arctan2(end[:, 1], end[:, 0]) - heading))
    d = future_xy[:, -1] - past_xy[:, -1]
    lateral = np.abs(-np.sin(heading) * d[:, 0] + np.cos(heading) * d[:, 1])
    m = max(len(past_xy), 1)
    return Shares(
        entries=len(past_xy), moving=int(moving.sum()),
        turning=float((moving & (turn > np.radians(TURN_DEG))).sum() / m),
        speed_change=float((moving & (np.abs(v_end - v_now) > SPEED_CHANGE_MPS)).sum() / m),
        lateral_shift=float((moving & (turn < np.radians(STRAIGHT_DEG)) & (lateral > LATERAL_M)).sum() / m))


def of_split(out: Path, split: str) -> Shares | None:
    """The shares of a split's tracks table in OUT (None when it has none), read a row group at a time."""
    from capsprep.pipeline.store import layout, parquet

    path = layout.table(out, "tracks", split)
    if not Path(path).is_file():
        return None
    cols = ["past_xy", "past_t_us", "past_yaw", "future_xy", "future_t_us"]
    _, parts = parquet.read_groups(path, "tracks", f"capsprep tracks --split {split} --out {out}", parquet.ROW_GROUP,
                                   columns=cols)
    arrays = {c: [] for c in cols}
    for part in parts:
        for c in cols:
            arrays[c].append(parquet.column_array(part, c))
    return shares(*(np.concatenate(arrays[c]) for c in cols))


@click.command()
@click.option("--out", "outs", type=click.Path(path_type=Path, exists=True, file_okay=False), multiple=True,
              required=True, help="An OUT whose tracks are written (repeat for several datasets).")
@click.option("--name", "names", multiple=True, help="What to call each OUT in the record (its path by default).")
@click.option("--record", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="Also save the shares as JSON here: {name: {split: counts and percentages}}.")
def main(outs: tuple[Path, ...], names: tuple[str, ...], record: Path | None) -> None:
    if names and len(names) != len(outs):
        raise click.UsageError("give a --name for every --out, or none")
    print(f"{'OUT':<40} {'split':<10} {'entries':>8} {'moving':>7} {'turning':>8} {'speed chg':>9} {'lateral':>8}")
    saved: dict[str, dict] = {}
    for out, name in zip(outs, names or [str(o) for o in outs]):
        for split in SPLITS:
            s = of_split(out, split)
            if s is not None:
                saved.setdefault(name, {})[split] = {  # percentages, as a page writes them
                    (f"{k}_pct" if isinstance(v, float) else k): round(100 * v, 1) if isinstance(v, float) else v
                    for k, v in asdict(s).items()}
                print(f"{name:<40} {split:<10} {s.entries:>8,} {s.moving:>7,} {s.turning:>8.1%} "
                      f"{s.speed_change:>9.1%} {s.lateral_shift:>8.1%}")
    if record:
        record.write_text(json.dumps(saved, indent=1) + "\n")


if __name__ == "__main__":
    main()
