"""Stage 1: agent tracks of the challenge entries, as fixed-length past / future windows.

`windows` is the pure core: flat, time-sorted annotation arrays + the rows of the current
annotations in, gathered past/future windows and a per-entry skip reason out. No prev/next
pointer is walked; every entry is a few vectorised index operations.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from capsprep.pipeline.config import TracksConfig
from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.geometry import MAX_MAP_M, unwrap_yaw
from capsprep.pipeline.splits import check_split
from capsprep.pipeline.store import dataset, layout, parquet

# Why an entry is skipped, each counted in the stage's summary. implausible_pose: beyond any city's map
# (MAX_MAP_M) or faster than a car between two annotations; nonmonotonic_time: a step of dt <= 0 (a repeated
# annotation) or a timestamp that is none; bad_rotation: a rotation that is not one; bad_size: a box size
# that is not a vehicle's.
SKIP_REASONS = ("unknown_token", "nonfinite_pose", "implausible_pose", "nonmonotonic_time", "bad_rotation",
                "bad_size", "gap", "short_future", "not_vehicle")


@dataclass
class Windows:
    past_idx: np.ndarray  # (N, T) flat rows, oldest first, edge-padded
    future_idx: np.ndarray  # (N, F)
    history_len: np.ndarray  # (N,)
    skip: np.ndarray  # (N,) object: "" or a reason in SKIP_REASONS


def windows(t_us: np.ndarray, xy: np.ndarray, inst: np.ndarray, rows: np.ndarray, cfg: TracksConfig,
            yaw: np.ndarray | None = None, size: np.ndarray | None = None) -> Windows:
    """Past (current + n_past) and future (n_future) annotation rows around each current row.

    :param t_us: (A,) timestamps, sorted by (instance, time); negative: no timestamp.
    :param xy: (A, 2) positions, same order.
    :param inst: (A,) instance id of each row.
    :param rows: (N,) flat row of each entry's current annotation; -1 for an unknown token.
    :param yaw: (A,) headings, NaN for a rotation that is none (checked when given).
    :param size: (A, 3) box sizes w, l, h (checked when given).
    """
    a = len(t_us)
    n_p, n_f = cfg.n_past, cfg.n_future
    max_gap = int(cfg.max_gap_s * 1e6)
    known = rows >= 0
    r = np.where(known, rows, 0)
    offsets_p = np.arange(-n_p, 1)  # oldest first, current last
    offsets_f = np.arange(1, n_f + 1)
    raw_p = r[:, None] + offsets_p[None, :]
    raw_f = r[:, None] + offsets_f[None, :]
    cp, cf = np.clip(raw_p, 0, a - 1), np.clip(raw_f, 0, a - 1)
    same_p = (raw_p >= 0) & (inst[cp] == inst[r][:, None])
    same_f = (raw_f < a) & (inst[cf] == inst[r][:, None])
    # A step back is real while it stays in the instance and its gap to the next is short.
    dt_p = np.diff(t_us[cp], axis=1)  # (N, T-1): gap between consecutive past rows
    ok_step = same_p[:, :-1] & (dt_p <= max_gap)
    # history is contiguous from the current row backwards
    real = np.ones_like(same_p)
    for j in range(n_p - 1, -1, -1):
        real[:, j] = real[:, j + 1] & ok_step[:, j]
    history_len = real.sum(axis=1)
    oldest = r - history_len + 1
    past_idx = np.where(real, cp, oldest[:, None])  # edge-pad with the oldest real annotation
    dt_f = np.diff(np.concatenate([t_us[r][:, None], t_us[cf]], axis=1), axis=1)
    gap_future = same_f & (dt_f > max_gap)
    gap_past = same_p[:, :-1] & (dt_p > max_gap)
    window = np.concatenate([past_idx, cf], axis=1)
    finite = np.isfinite(xy[window]).all(axis=(1, 2))
    in_track = np.concatenate([np.ones_like(same_p), same_f], axis=1)  # past rows are the instance's (padded)
    step_dt, step_m = _steps(t_us, xy, window, in_track)

    skip = np.full(len(rows), "", dtype=object)
    skip[~same_f.all(axis=1)] = "short_future"
    skip[gap_future.any(axis=1) | gap_past.any(axis=1)] = "gap"
    bad = _implausible(t_us[window], xy[window], step_dt, step_m, in_track, cfg,
                       None if yaw is None else yaw[window], None if size is None else size[r])
    skip[(skip == "") & (bad != "")] = bad[(skip == "") & (bad != "")]
    skip[~finite] = "nonfinite_pose"
    skip[~known] = "unknown_token"
    return Windows(past_idx, cf, history_len, skip)


def _steps(t_us: np.ndarray, xy: np.ndarray, window: np.ndarray, in_track: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(dt in us, distance in m) between consecutive annotations of each window's track; a pair that is the same
    annotation twice (the edge padding of a short history) or leaves the track counts as dt 1 us, 0 m: no step."""
    none = (window[:, 1:] == window[:, :-1]) | ~(in_track[:, 1:] & in_track[:, :-1])
    dt = np.where(none, 1, np.diff(t_us[window], axis=1))
    with np.errstate(invalid="ignore", over="ignore"):
        dist = np.where(none, 0.0, np.linalg.norm(np.diff(xy[window], axis=1), axis=-1))
    return dt, dist


def _implausible(t_w: np.ndarray, xy_w: np.ndarray, step_dt: np.ndarray, step_m: np.ndarray, in_track: np.ndarray,
                 cfg: TracksConfig, yaw_w: np.ndarray | None, wlh: np.ndarray | None) -> np.ndarray:
    """Per window, the first reason its annotations are damaged data ("" when none), over its track's rows."""
    out = np.full(len(t_w), "", dtype=object)
    if wlh is not None:
        out[~(np.isfinite(wlh).all(axis=1) & (wlh > 0).all(axis=1) & (wlh <= cfg.max_size_m).all(axis=1))] = "bad_size"
    if yaw_w is not None:
        out[~(np.isfinite(yaw_w) | ~in_track).all(axis=1)] = "bad_rotation"
    with np.errstate(invalid="ignore"):
        too_fast = (step_dt > 0) & (step_m > cfg.max_speed_mps * np.maximum(step_dt, 0) / 1e6)
        far = ((np.abs(xy_w) > MAX_MAP_M).any(axis=2) & in_track).any(axis=1)
    out[too_fast.any(axis=1) | far] = "implausible_pose"
    out[(step_dt <= 0).any(axis=1) | ((t_w < 0) & in_track).any(axis=1)] = "nonmonotonic_time"
    return out


# --- the thin shell: devkit in, Parquet out -------------------------------------------------------

def run_tracks(dataroot, version: str, out, split: str, cfg: TracksConfig, overwrite: bool = False,
               only: list[str] | None = None) -> dict:
    """Stage 1 for one split. Returns a summary; writes tracks/<split>.parquet atomically. `only`: these of the
    split's entries, in the split's order (`capsprep plan` measures the stages on a sample of a split)."""
    from capsprep.pipeline.devkit import annindex, door  # the door loads nuscenes: only when the stage runs

    t0 = time.perf_counter()
    dataroot = Path(dataroot)
    check_split(version, split)
    door.check_dataroot(dataroot, version)
    entries = door.challenge_entries(split, dataroot)
    if only is not None:
        wanted = set(only)
        entries = [e for e in entries if e in wanted]
    dataset.check(out, dataroot, version)  # recorded (claimed) once the first output is written, below
    path = layout.table(out, "tracks", split)
    tables_hash, inputs_hash = _input_hashes(dataroot, version, split, cfg, only)
    if not overwrite and parquet.up_to_date(path, inputs_hash):
        dataset.claim(out, dataroot, version)
        return {"split": split, "written": None, "path": path, "elapsed": time.perf_counter() - t0}
    if not entries:
        raise CapsprepError(f"split {split!r} has no challenge entries in {dataroot}")

    dims = {"T": cfg.n_past + 1, "F": cfg.n_future}
    meta = {"stage": "tracks", "split": split, "config": cfg.to_dict(), "inputs_hash": inputs_hash,
            "dataroot": str(dataroot), "version": version}
    skipped: dict[str, str] = {}
    with door.reading_tables(dataroot, version):  # a token that names no record: one line
        nusc = door.open_nuscenes(dataroot, version)
        # the split's instances' annotations, read out of the cached index: the stage holds its split, not the
        # dataset (an entry's past and future are its instance's)
        idx = annindex.cached(nusc, layout.local_cache(out, "cache"), tables_hash)[0].of_instances(
            e.split("_", 1)[0] for e in entries)
        scenes = _scene_lookups(nusc)
        # entries a row group at a time: beyond the tables and the split's index the stage holds one group
        with parquet.table_writer(path, "tracks", dims, meta) as table:
            for lo in range(0, len(entries), parquet.ROW_GROUP):
                part = entries[lo:lo + parquet.ROW_GROUP]
                # an entry is "<instance>_<sample>": one without the separator names no annotation (unknown_token)
                inst_tok, sample_tok = (list(x) for x in zip(*((e.split("_", 1) + [""])[:2] for e in part)))
                lookups = (_categories(nusc, inst_tok), *scenes, _sample_scenes(nusc, sample_tok))
                columns, skip = _track_rows(part, inst_tok, sample_tok, idx.rows_of(inst_tok, sample_tok), idx, cfg,
                                            lookups, split)
                skipped.update(skip)
                table.write(columns)
            reasons = {r: int(sum(1 for v in skipped.values() if v == r)) for r in SKIP_REASONS}
            table.meta.update({"skip_counts": reasons, "skipped": sorted(skipped.items())})
    dataset.claim(out, dataroot, version)  # with the first output, not before it: a failed run claims nothing
    written = table.rows
    return {"split": split, "written": written, "skipped": reasons, "path": path,
            "elapsed": time.perf_counter() - t0}


def _track_rows(entries: list[str], inst_tok: list[str], sample_tok: list[str], rows: np.ndarray, idx,
                cfg: TracksConfig, lookups: tuple, split: str) -> tuple[dict, dict]:
    """The tracks rows of these entries (the columns of the schema) and the skipped ones with their reason.
    `rows`: each entry's annotation row in the index (-1: none)."""
    cat_of_inst, scene_name, map_of, sample_scene = lookups
    w = windows(idx.t_us, idx.xy, idx.inst, rows, cfg, idx.yaw, idx.size)
    category = np.array([cat_of_inst.get(i, "") for i in inst_tok], dtype=object)
    w.skip[(w.skip == "") & ~np.char.startswith(category.astype(str), "vehicle.")] = "not_vehicle"
    keep = np.flatnonzero(w.skip == "")
    skipped = {entries[k]: w.skip[k] for k in np.flatnonzero(w.skip != "")}
    pi, fi = w.past_idx[keep], w.future_idx[keep]
    scenes = [sample_scene[sample_tok[k]] for k in keep]
    columns = {
        "entry": [entries[k] for k in keep], "instance_token": [inst_tok[k] for k in keep],
        "sample_token": [sample_tok[k] for k in keep],
        "scene_name": [scene_name[s] for s in scenes], "scene_token": scenes, "map_name": [map_of[s] for s in scenes],
        "split": [split] * len(keep), "category": [str(category[k]) for k in keep],
        "timestamp_us": idx.t_us[pi[:, -1]], "history_len": w.history_len[keep].astype(np.int32),
        "past_t_us": idx.t_us[pi], "past_xy": idx.xy[pi], "past_yaw": unwrap_yaw(idx.yaw[pi]),
        "future_t_us": idx.t_us[fi], "future_xy": idx.xy[fi], "size_wlh": idx.size[pi[:, -1]],
    }
    return columns, skipped


def _input_hashes(dataroot: Path, version: str, split: str, cfg: TracksConfig,
                  only: list[str] | None = None) -> tuple[str, str]:
    """(the annotation tables' digest, which keys the annotation index cache; the stage's inputs digest,
    which also covers the prediction split, the split and the config)."""
    split_file = dataroot / "maps" / "prediction" / "prediction_scenes.json"
    tables_hash = dataset.tables_digest(dataroot, version)  # the dataset's identity too: hashed once per process
    return tables_hash, parquet.file_digest(split_file, extra={"tables": tables_hash, "split": split,
                                                               "version": version, "config": cfg.to_dict(),
                                                               **({"only": only} if only is not None else {})})


def _categories(nusc, inst_tok: list[str]) -> dict:
    """instance token -> category name, for these instances (a token the tables lack is left out)."""
    out = {}
    for tok in set(inst_tok):
        try:
            inst = nusc.get("instance", tok)
        except KeyError:
            continue  # the entry names no annotation: skipped as unknown_token
        out[tok] = nusc.get("category", inst["category_token"])["name"]  # a dangling category: the tables' error
    return out


def _scene_lookups(nusc) -> tuple[dict, dict]:
    """(scene token -> scene name, scene token -> map location)."""
    scene_name = {sc["token"]: sc["name"] for sc in nusc.scene}
    return scene_name, {sc["token"]: nusc.get("log", sc["log_token"])["location"] for sc in nusc.scene}


def _sample_scenes(nusc, sample_tok: list[str]) -> dict:
    """sample token -> scene token, for these samples (a token the tables lack is left out)."""
    out = {}
    for tok in set(sample_tok):
        try:
            out[tok] = nusc.get("sample", tok)["scene_token"]
        except KeyError:
            pass
    return out
