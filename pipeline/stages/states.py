"""Stage 2 maths: state rows s_t = [v_x, v_y, a_x, a_y, yaw] and targets, pure numpy.

Velocities and accelerations are finite differences of the annotated positions over their real
timestamps (nuScenes key frames are not exactly 0.5 s apart). Rows before the real history
(edge-padded by stage 1) get the first defined value; with no difference at all, 0.
"""

from __future__ import annotations

import json
import time

import numpy as np

from capsprep.pipeline.config import StatesConfig
from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.geometry import unwrap_yaw
from capsprep.pipeline.splits import splits_of
from capsprep.pipeline.store import advice, layout, location, parquet


def _backfill(x: np.ndarray) -> np.ndarray:
    """Fill NaN rows along axis 1 from the next defined row (the history starts defined late)."""
    x = x.copy()
    for j in range(x.shape[1] - 2, -1, -1):
        x[:, j] = np.where(np.isnan(x[:, j]), x[:, j + 1], x[:, j])
    return np.nan_to_num(x, nan=0.0)


def state_rows(t_us: np.ndarray, xy: np.ndarray, yaw: np.ndarray, history_len: np.ndarray) -> np.ndarray:
    """(N, T, 5) raw states from (N, T) timestamps, (N, T, 2) positions, (N, T) yaw, oldest first.

    Row j is real when j >= T - history_len. v_j needs rows j-1, j real; a_j needs j-2..j.
    """
    n, t = t_us.shape
    real = np.arange(t)[None, :] >= (t - history_len)[:, None]
    dt = np.diff(t_us, axis=1) / 1e6  # (N, T-1)
    both = real[:, 1:] & real[:, :-1]
    safe_dt = np.where(both, dt, 1.0)
    v = np.full((n, t, 2), np.nan)
    v[:, 1:] = np.where(both[..., None], np.diff(xy, axis=1) / safe_dt[..., None], np.nan)
    a = np.full((n, t, 2), np.nan)
    a[:, 2:] = (v[:, 2:] - v[:, 1:-1]) / safe_dt[:, 1:, None]
    out = np.empty((n, t, 5))
    out[..., 0:2] = _backfill(v)
    out[..., 2:4] = _backfill(a)
    out[..., 4] = unwrap_yaw(yaw)
    return out


def targets(past_xy: np.ndarray, future_xy: np.ndarray) -> np.ndarray:
    """Future positions relative to the last observed position, global axes (the paper's Y)."""
    return future_xy - past_xy[:, -1:, :]


def standardisation(states: np.ndarray, history_len: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Per-feature mean and std over the real rows of (N, T, 5) states."""
    t = states.shape[1]
    real = np.arange(t)[None, :] >= (t - history_len)[:, None]
    rows = states[real]
    return rows.mean(axis=0), rows.std(axis=0), int(rows.shape[0])


def merged(a: tuple[np.ndarray, np.ndarray, int], b: tuple[np.ndarray, np.ndarray, int]):
    """The (mean, std, n) of two parts' rows together, from each part's (Chan et al.'s pairwise update): a split
    standardised a row group at a time holds one group, not the split. One part is returned as it is, so a split
    of one group gets numpy's own figures."""
    (ma, sa, na), (mb, sb, nb) = a, b
    if not na or not nb:
        return a if na else b
    n, delta = na + nb, mb - ma
    m2 = sa ** 2 * na + sb ** 2 * nb + delta ** 2 * (na * nb / n)
    return ma + delta * (nb / n), np.sqrt(m2 / n), n


def standardise(states: np.ndarray, mean: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """(states - mean) / scale, with the statistics' `scale` (StatesConfig.scale: the std, or 1 for no spread)."""
    return (states - mean) / scale


# --- the thin shell: tracks Parquet in, states Parquet (+ statistics of the named split) out --------

def read_stats(out, stats_split: str = "train") -> dict:
    p = layout.stats(out, stats_split)
    if not location.is_file(p):
        raise CapsprepError(f"standardisation statistics {p} are missing: run "
                            f"`{advice.capsprep('states', split=stats_split, out=out)}`")
    return json.loads(location.read_text(p))


STATE_INPUTS = ("past_t_us", "past_xy", "past_yaw", "history_len")  # what a state row is computed from


def _raw_states(table, parquet, names=None) -> tuple[dict, np.ndarray]:
    """The columns `names` (default: all) and the raw state rows. Text columns stay Arrow arrays, passed
    through to the writer: as numpy they are a Python str per cell, most of a split's memory."""
    import pyarrow as pa

    cols = {name: table.column(name) if pa.types.is_string(table.schema.field(name).type)
            else parquet.column_array(table, name) for name in (names or table.column_names)}
    return cols, state_rows(cols["past_t_us"], cols["past_xy"], cols["past_yaw"], cols["history_len"])


def compute_stats(out, stats_split: str, cfg) -> dict:
    """Mean / std of the real state rows of `stats_split`, from its tracks (cached in states/stats-<split>.json).

    Computed from the tracks, not from that split's states output, so no stage order is imposed:
    any split may be standardised first, always with the named split's statistics.
    """
    src = layout.table(out, "tracks", stats_split)
    if not location.is_file(src):
        raise CapsprepError(f"statistics split {stats_split!r} has no tracks ({src}): run "
                            f"`{advice.capsprep('tracks', split=stats_split, out=out)}` first")
    tracks_hash = parquet.file_digest(src)
    path = layout.stats(out, stats_split)
    if location.is_file(path):
        try:
            old = json.loads(location.read_text(path))
            # as the file has it: JSON's lists where the config has tuples (compared as they were, it never matched)
            if old.get("tracks_hash") == tracks_hash and old.get("config") == json.loads(json.dumps(cfg.to_dict())):
                return old
        except ValueError:
            pass  # a damaged statistics file is recomputed
    _, parts = parquet.read_groups(src, "tracks", advice.later("tracks", split=stats_split, out=out),
                                   parquet.ROW_GROUP, list(STATE_INPUTS))  # only what a state row is made of
    total = (0.0, 0.0, 0)  # no rows yet: the first group's figures replace it
    for part in parts:  # a group at a time
        cols, raw = _raw_states(part, parquet, STATE_INPUTS)
        if not np.isfinite(raw).all():
            raise CapsprepError(f"non-finite states in {stats_split}: check the tracks in {src}")
        total = merged(total, standardisation(raw, cols["history_len"]))
    mean, std, n = total
    if n == 0:
        raise CapsprepError(f"statistics split {stats_split!r} has no entries: cannot standardise with it")
    scale = cfg.scale(std)
    stats = {"features": list(cfg.features), "mean": mean.tolist(), "std": std.tolist(), "scale": scale.tolist(),
             "unscaled": [f for f, s, x in zip(cfg.features, std, scale) if x != s], "rows": n,
             "computed_on": stats_split, "tracks_file": f"tracks/{str(src).rsplit('/', 1)[-1]}",
             "tracks_hash": tracks_hash, "config": cfg.to_dict()}
    location.put_bytes(path, json.dumps(stats, indent=2).encode())
    return stats


def run_states(out, split: str, cfg=None, overwrite: bool = False, stats_split: str | None = None) -> dict:
    """Stage 2 for `split`: raw state rows, and the statistics of `stats_split` (default: the training split of
    the version the tracks came from: train for trainval, mini_train for mini) that the loader standardises with."""
    cfg = cfg or StatesConfig()
    t0 = time.perf_counter()
    src = layout.table(out, "tracks", split)
    tmeta, parts = parquet.read_groups(src, "tracks", advice.later("tracks", split=split, out=out),
                                       parquet.ROW_GROUP)
    stats_split = stats_split or splits_of(tmeta["version"]).train
    stats_src = parquet.read_meta(layout.table(out, "tracks", stats_split))
    if stats_src and (stats_src.get("dataroot"), stats_src.get("version")) != (tmeta["dataroot"], tmeta["version"]):
        raise CapsprepError(f"statistics split {stats_split!r} was made from {stats_src.get('dataroot')} "
                            f"({stats_src.get('version')}), {split} from {tmeta['dataroot']} ({tmeta['version']})")
    stats = compute_stats(out, stats_split, cfg)
    inputs_hash = parquet.file_digest(src, extra={"config": cfg.to_dict(), "stats": stats})
    path = layout.table(out, "states", split)
    if not overwrite and parquet.up_to_date(path, inputs_hash):
        return {"split": split, "written": None, "path": path, "stats_split": stats_split,
                "unscaled": stats.get("unscaled", []), "elapsed": time.perf_counter() - t0}
    meta = {"stage": "states", "split": split, "config": cfg.to_dict(), "inputs_hash": inputs_hash, "stats": stats,
            "tracks_meta": {k: tmeta[k] for k in ("inputs_hash", "dataroot", "version", "config")}}
    with parquet.table_writer(path, "states", tmeta["dims"], meta) as table:  # a row group at a time
        for part in parts:
            cols, raw = _raw_states(part, parquet)
            if not np.isfinite(raw).all():
                raise CapsprepError(f"non-finite states in {split}: check the tracks in {src}")
            cols["states"] = raw
            cols["target_xy"] = targets(cols["past_xy"], cols["future_xy"])
            table.write(cols)
    return {"split": split, "written": table.rows, "path": path, "stats_split": stats_split,
            "unscaled": stats["unscaled"], "elapsed": time.perf_counter() - t0}
