"""Stage 3 shell: render every sample's chunks into a sharded Zarr v3 store + a Parquet index.

The lifecycle is the shard-stage engine's (`store/shard_stage.py`, shared with the devkit's input
representation): the store is built in `render/.<split>.zarr.partial/`, committed shard by shard
(`shards.py`), and swapped in with its index at the end; the previous complete store stays readable at
`render/<split>.zarr` until then. This file says what a render row is and how a shard is drawn.
"""

from __future__ import annotations

import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import Crc32cCodec, ZstdCodec

from capsprep import schemas
from capsprep.pipeline import __version__
from capsprep.pipeline import layers as maplayers
from capsprep.pipeline.config import RenderConfig
from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.maps import map_cache
from capsprep.pipeline.maps.mapcheck import MAP_ISSUES, map_issues
from capsprep.pipeline.maps.mapindex import build_map_index
from capsprep.pipeline.maps.raster import agent_boxes, centre_index, crop_layers, render_chunk, to_out_px
from capsprep.pipeline.store import advice, cluster, dataset, layout, location, parquet, readers, shard_stage, shards
from capsprep.pipeline.store.commit import Partial, commit_shard
from capsprep.pipeline.store.shard_stage import Plan, ShardStage

ARRAYS = ("states", "target", "history_len", "origin", "issue", "layers")  # commit order: layers last
# map name -> (how it was loaded, MapRaster or MapIndex): loaded once per process, inherited by forks
_MAPS: dict = {}


def load_maps(dataroot, names: list[str], cfg: RenderConfig, out=None, progress: bool = True,
              build: bool = True, keys: dict[str, str] | None = None, workers: int = 1) -> None:
    """Load each map at most once per process (forked workers inherit them): its cached raster
    (`map_cache.py`, built on first use) or, with map_source "polygons", its STRtree-indexed polygons.
    With `workers` > 1, the caches that a folder OUT lacks are built first, one map per forked worker.

    Real map-expansion files are 50-150 MB and take the devkit seconds each, so say which and how long.
    """
    from capsprep.pipeline.devkit import door

    how = (str(Path(dataroot).resolve()), cfg.drawn, cfg.line_width_m, cfg.map_source, cfg.px_per_m,
           str(out) if cfg.map_source == "raster" else None)

    def stamp(name: str) -> tuple:  # a map file edited since it was loaded is loaded again
        path = map_cache.map_file(dataroot, name)
        return (*how, *((path.stat().st_mtime_ns, path.stat().st_size) if path.is_file() else ()))

    todo = [n for n in names if _MAPS.get(n, (None,))[0] != stamp(n)]
    if not todo:
        return
    t0 = time.perf_counter()
    if cfg.map_source == "raster" and build and workers > 1 and not location.is_remote(out):
        _build_caches(dataroot, out, todo, cfg, workers, progress)
    for name in todo:  # a cache built here says so on a line of its own; the summary line comes after them
        if cfg.map_source == "raster":
            m = map_cache.open_map_raster(dataroot, out, name, cfg.drawn, cfg.px_per_m, progress, build=build,
                                          key=(keys or {}).get(name), line_width_m=cfg.line_width_m)
        else:
            m = build_map_index(door.open_map(Path(dataroot), name), cfg.drawn, cfg.line_width_m)
        _MAPS[name] = (stamp(name), m)
    if progress:
        print(f"loaded maps ({cfg.map_source}): {', '.join(todo)} in {time.perf_counter() - t0:.1f} s", flush=True)


def _build_caches(dataroot, out, names: list[str], cfg: RenderConfig, workers: int, progress: bool) -> None:
    """The map caches that OUT lacks, built at once over forked workers: each is one city map drawn whole
    (seconds to minutes on nuScenes' maps), independent of the others. Each worker writes its own cache the way a
    lone build does (a private folder, then one rename), so a build that dies leaves nothing half made."""
    missing = [n for n in names if not map_cache.is_built(dataroot, out, n, cfg.drawn, cfg.px_per_m, cfg.line_width_m)]
    if len(missing) < 2:
        return
    t0 = time.perf_counter()
    jobs = [(dataroot, out, n, cfg) for n in missing]
    shards.run_tasks(_build_cache, jobs, workers, "map caches", progress, len(jobs), lambda _: 1, unit="map")
    if progress:
        print(f"map caches: {len(jobs)} built on {min(workers, len(jobs))} workers in {time.perf_counter() - t0:.1f} s",
              flush=True)


def _build_cache(job: tuple) -> str:
    dataroot, out, name, cfg = job
    map_cache.open_map_raster(dataroot, out, name, cfg.drawn, cfg.px_per_m, progress=False,
                              line_width_m=cfg.line_width_m)
    return name


def loaded_map(name: str):
    """A map `load_maps` loaded in this process (its MapRaster or MapIndex)."""
    return _MAPS[name][1]


def drawn_names(cfg: RenderConfig) -> tuple[str, ...]:
    """The layers `render_sample` returns: what is drawn from the map, then the agent."""
    return (*cfg.drawn, maplayers.AGENT)


def stored(cfg: RenderConfig) -> list[int]:
    """Where each of the store's layers is in `render_sample`'s output."""
    names = drawn_names(cfg)
    return [names.index(n) for n in cfg.layers]


class ChunkMemo:
    """The map chunks of the poses seen last, by (map, centre, angle): a chunk is a pure function of them.

    A track's consecutive entries share most of their observed steps (the entries are 1 s apart, the steps
    0.5 s: three of five), and a short history repeats its oldest pose, so about a third to a half of a
    shard's crops are ones it has just made (1.5x / 1.9x fewer on the real recordings / synth). Bounded in
    bytes; one per shard, so that the store is the same however the shards are dealt."""

    def __init__(self, max_bytes: int = 16 << 20):
        from collections import OrderedDict

        self.chunks: OrderedDict = OrderedDict()
        self.max_bytes, self.bytes = max_bytes, 0

    def crop(self, m, centre: tuple[float, float], extent: float, angle: float) -> np.ndarray:
        """`crop_layers`' chunk: [D, raw, raw]."""
        key = (id(m), centre, angle)
        chunk = self.chunks.get(key)
        if chunk is not None:
            self.chunks.move_to_end(key)
            return chunk
        chunk = crop_layers(m.pixels, m.lattice, centre, extent, angle)
        self.chunks[key] = chunk
        self.bytes += chunk.nbytes
        while self.bytes > self.max_bytes and len(self.chunks) > 1:
            self.bytes -= self.chunks.popitem(last=False)[1].nbytes
        return chunk


def render_sample(m, past_xy: np.ndarray, past_yaw: np.ndarray, size_wlh: np.ndarray, cfg: RenderConfig,
                  memo: ChunkMemo | None = None):
    """[T, D + 1, P, P] layers of one sample (`drawn_names`: the D drawn from the map, then the agent): a chunk
    per observed step, centred on that step's position.

    :param m: the map as a `MapRaster` (chunks are crops of it) or a `MapIndex` (polygons are filled).
    :param memo: the chunks made for the samples before (a shard's); None makes each one afresh.
    """
    if not hasattr(m, "lattice"):
        return _render_polygons(m, past_xy, past_yaw, size_wlh, cfg)
    out = raw_chunks(m, past_xy, past_yaw, size_wlh, cfg, memo or ChunkMemo(0))
    return to_out_px(out, cfg.out_px)


def raw_chunks(m, past_xy: np.ndarray, past_yaw: np.ndarray, size_wlh: np.ndarray, cfg: RenderConfig,
               memo: ChunkMemo, out: np.ndarray | None = None, agent: bool = True) -> np.ndarray:
    """`render_sample`'s [T, D + 1, raw, raw] chunks from a `MapRaster`, before the resize to P (into `out`, zeros,
    when given; without the agent's box when not `agent`)."""
    nl, raw, t_n = len(cfg.drawn), cfg.raw_px, len(past_xy)
    out = np.zeros((t_n, nl + 1, raw, raw), np.uint8) if out is None else out
    ok = np.isfinite(past_xy).all(axis=1) & np.isfinite(past_yaw)
    for t in np.flatnonzero(ok):
        centre = (float(past_xy[t, 0]), float(past_xy[t, 1]))
        angle = (float(past_yaw[t]) - np.pi / 2) if cfg.rotate_to_heading else 0.0  # as render_chunk turns it
        out[t, :nl] = memo.crop(m, centre, cfg.extent_m, angle)
    if agent:
        out[:, nl] = agent_boxes(past_xy, past_yaw, (float(size_wlh[1]), float(size_wlh[0])), cfg.extent_m,
                                 cfg.px_per_m, cfg.rotate_to_heading)
    return out


def _render_polygons(mi, past_xy, past_yaw, size_wlh, cfg: RenderConfig):
    half = cfg.extent_m * (1.5 if cfg.rotate_to_heading else 1.0) + 1.0
    out = np.zeros((len(past_xy), len(cfg.drawn) + 1, cfg.out_px, cfg.out_px), np.uint8)
    for t, (c, yaw) in enumerate(zip(past_xy, past_yaw)):
        if not (np.isfinite(c).all() and np.isfinite(yaw)):
            continue
        centre = (float(c[0]), float(c[1]))
        rings = [mi.query(layer, centre, half) for layer in cfg.drawn]
        out[t] = render_chunk(rings, centre, float(yaw), (float(size_wlh[1]), float(size_wlh[0])),
                              cfg.extent_m, cfg.px_per_m, cfg.out_px, cfg.rotate_to_heading)
    return out


BLOCK = 32  # samples drawn and resized together: numpy's per-call cost paid once, a few MB in flight


def _render_rows(data: dict, cfg: RenderConfig) -> dict[str, np.ndarray]:
    n, t_n = len(data["map_name"]), data["past_xy"].shape[1]
    names, keep = drawn_names(cfg), stored(cfg)
    maps = [loaded_map(name) for name in data["map_name"]]
    if all(hasattr(m, "lattice") for m in maps):  # raster maps: BLOCK samples' chunks at a time, resized at once
        memo, raw = ChunkMemo(), cfg.raw_px
        full = np.empty((n, t_n, len(names), cfg.out_px, cfg.out_px), np.uint8)
        for lo in range(0, n, BLOCK):
            b, rows = min(BLOCK, n - lo), slice(lo, min(n, lo + BLOCK))
            block = np.zeros((b, t_n, len(names), raw, raw), np.uint8)
            for k in range(lo, lo + b):
                raw_chunks(maps[k], data["past_xy"][k], data["past_yaw"][k], data["size_wlh"][k], cfg, memo,
                           block[k - lo], agent=False)
            size = np.repeat(data["size_wlh"][rows].astype(float), t_n, axis=0)  # each step its sample's box
            block[:, :, -1] = agent_boxes(data["past_xy"][rows].reshape(-1, 2), data["past_yaw"][rows].reshape(-1),
                                          (size[:, 1], size[:, 0]), cfg.extent_m, cfg.px_per_m,
                                          cfg.rotate_to_heading).reshape(b, t_n, raw, raw)
            full[rows] = to_out_px(block, cfg.out_px)
    else:
        full = np.stack([render_sample(m, data["past_xy"][k], data["past_yaw"][k], data["size_wlh"][k], cfg)
                         for k, m in enumerate(maps)])
    inside = np.stack([m.inside_extent(xy) for m, xy in zip(maps, data["past_xy"])]).reshape(n, t_n)
    issue = map_issues(full, names, data["past_xy"], data["past_yaw"], inside, data["history_len"],
                       cfg.min_drivable_frac)
    origin = np.concatenate([data["past_xy"][:, -1], data["past_yaw"][:, -1:]], axis=1)
    layers = full if keep == list(range(len(names))) else np.ascontiguousarray(full[:, :, keep])
    return {"layers": layers, "issue": issue, "origin": origin,
            "states": data["states"].astype(np.float32), "target": data["target_xy"].astype(np.float32),
            "history_len": data["history_len"].astype(np.int8)}


@dataclass(frozen=True)
class RenderTask:
    """One shard's work, whole: a worker anywhere (forked, or a cluster's on another host) rebuilds what it
    needs from it (the maps from their cache, by key) and needs nothing inherited."""

    shard: int
    lo: int  # the shard's first row
    data: dict  # its rows of the states table, and each row's map_name
    partial: Partial  # where it is committed
    cfg: RenderConfig
    dataroot: Path
    out: Path | str  # OUT: the map cache's folder or bucket
    keys: dict | None  # map name -> cache key, for a worker with no dataroot (a bucket's OUT)


def _write_shard(task: RenderTask) -> tuple[int, np.ndarray]:
    """Render one shard and commit it into the partial store. Returns (shard, issue codes).

    Forked workers inherit the maps; a cluster's worker loads them once per process, from the cache
    the client built (never rebuilding it)."""
    task.partial.check_visible()
    load_maps(task.dataroot, sorted(set(task.data["map_name"])), task.cfg, task.out, progress=False, build=False,
              keys=task.keys)
    arrays = _render_rows(task.data, task.cfg)
    commit_shard(task.partial, task.shard, task.lo, arrays, ARRAYS)
    return task.shard, arrays["issue"]


def _create_store(path: Path, n: int, dims: dict, cfg: RenderConfig, attrs: dict) -> None:
    s = cfg.shard_samples
    t, f, p, nl = dims["T"], dims["F"], cfg.out_px, len(cfg.layers)
    group = zarr.open_group(path, mode="w", attributes=attrs)
    comp = [ZstdCodec(level=cfg.codec_level), Crc32cCodec()]  # a checksum on every chunk (and shard index)
    group.create_array("layers", shape=(n, t, nl, p, p), dtype="uint8", chunks=(min(cfg.chunk_samples, s), t, nl, p, p),
                       shards=(s, t, nl, p, p), compressors=comp, fill_value=0,
                       **schemas.array_meta("render_store", "layers"))
    for name, shape, dtype in (("states", (t, 5), "float32"), ("target", (f, 2), "float32"),
                               ("history_len", (), "int8"), ("origin", (3,), "float64"), ("issue", (), "int8")):
        group.create_array(name, shape=(n, *shape), dtype=dtype, chunks=(s, *shape), compressors=comp, fill_value=0,
                           **schemas.array_meta("render_store", name))


ROW_ARRAYS = ("past_xy", "past_yaw", "size_wlh", "history_len", "states", "target_xy")  # what a shard is drawn from
ROW_NAMES = ("entry", "instance_token", "sample_token", "scene_name", "map_name")  # what the index says of each row
# stored as float32 and int8 (`_render_rows`): held so from the start, the same bytes in half the memory
ROW_DTYPES = {"states": np.float32, "target_xy": np.float32, "history_len": np.int8}


def read_rows(src, split: str, out) -> tuple[dict[str, np.ndarray], dict]:
    """(arrays, the table's metadata): what render keeps of the split's states table for the whole run, ROW_ARRAYS
    and each row's map_name. Its forked workers inherit it, so it weighs once per process (`capsprep plan`
    calibrates it).

    Only these columns, a row group at a time: what decoding the whole table leaves in Arrow's allocator stayed
    in the process and in every worker (2.5 kB a row, 137 MB of RSS at 55k rows). The index's names are read
    only once the shards are in (`read_names`): 0.9 kB a row of Python strings, held through the run and
    counted again in each forked worker, for a table written at the end."""
    import pyarrow.compute as pc

    hint = advice.later("states", split=split, out=out)
    smeta, parts = parquet.read_groups(src, "states", hint, parquet.ROW_GROUP, [*ROW_ARRAYS, "map_name"])
    arrays: dict[str, list[np.ndarray]] = {name: [] for name in (*ROW_ARRAYS, "map_name")}
    for part in parts:
        for name in ROW_ARRAYS:
            arrays[name].append(_row_array(part, name))
        coded = pc.dictionary_encode(part.column("map_name")).combine_chunks()  # one str object per map
        arrays["map_name"].append(np.asarray(coded.dictionary.to_pylist(), object)[coded.indices.to_numpy()])
    if not arrays["map_name"]:  # no row: the table as it is (its columns' shapes from the schema)
        table, smeta = parquet.read_table(src, "states", hint)
        return {name: _row_array(table, name) for name in ROW_ARRAYS} | {"map_name": np.array([], object)}, smeta
    return {name: np.concatenate(a) for name, a in arrays.items()}, smeta


def _row_array(table, name: str) -> np.ndarray:
    a = parquet.column_array(table, name)
    return a.astype(ROW_DTYPES[name], copy=False) if name in ROW_DTYPES else a


def read_names(src, split: str, out, digest: str, extra: dict) -> object:
    """The index's ROW_NAMES of the split's states table, as a DataFrame, read when the shards are in: refused in
    one line when the table is no longer the one render started from (`digest`, its `parquet.file_digest` with
    `extra`), whose names would not be the store's rows."""
    hint = advice.later("states", split=split, out=out)
    if parquet.file_digest(src, extra=extra) != digest:
        raise CapsprepError(f"{src} changed while render {split} ran (the states stage rerun beside it?): its rows "
                            f"may not be the store's; rerun `{advice.capsprep('render', split=split, out=out)}`")
    import pandas as pd

    _, parts = parquet.read_groups(src, "states", hint, parquet.ROW_GROUP, list(ROW_NAMES))
    frames = [part.to_pandas() for part in parts]
    return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame({k: [] for k in ROW_NAMES})


def run_render(dataroot, out, split: str, cfg: RenderConfig, workers: int = 1, overwrite: bool = False,
               limit_shards: int | None = None, progress: bool = True, scheduler: str | None = None,
               scheduler_timeout_s: float = cluster.TIMEOUT_S) -> dict:
    """Stage 3 for one split. `limit_shards` stops after that many new shards (to test resumption).
    `scheduler`: run the shard tasks on a Dask cluster (`cluster.py`) instead of `workers` forks, refused
    when none answers within `scheduler_timeout_s`."""

    t0 = time.perf_counter()
    if scheduler is not None:
        cluster.parse(scheduler)  # a malformed address fails before any work
    src = layout.table(out, "states", split)
    cols, smeta = read_rows(src, split, out)
    mnames = cols.pop("map_name")
    tracks_meta = smeta.get("tracks_meta", {})
    dataset.claim(out, dataroot, tracks_meta.get("version", ""))
    df_meta = {k: smeta[k] for k in ("inputs_hash", "stats", "dims")}
    extra = {"config": cfg.to_dict(), "code": __version__}
    inputs_hash = parquet.file_digest(src, extra=extra)
    stage = ShardStage("render", out, split, inputs_hash, cfg.to_dict())
    if stage.up_to_date(overwrite):
        return {"split": split, "written": None, "path": stage.final, "elapsed": time.perf_counter() - t0}

    n = len(mnames)
    if n == 0:
        raise CapsprepError(f"split {split} has no samples to render")
    load_maps(dataroot, sorted(set(mnames)), cfg, out, progress, workers=workers)

    s = cfg.shard_samples
    attrs = _store_attrs(cfg, split, n, df_meta, inputs_hash)
    where = str(out) if location.is_remote(out) else Path(out).resolve()
    # a worker with a bucket for OUT may have no dataroot either: it gets each map's cache key with its task
    keys = ({n: map_cache.key_of(dataroot, n, cfg.drawn, cfg.px_per_m, cfg.line_width_m) for n in sorted(set(mnames))}
            if location.is_remote(out) and cfg.map_source == "raster" else None)

    def task(i: int, lo: int, hi: int, partial) -> RenderTask:
        data = {k: v[lo:hi] for k, v in cols.items()}
        data["map_name"] = mnames[lo:hi]
        return RenderTask(i, lo, data, partial, cfg, Path(dataroot).resolve(), where, keys)

    def index(grp) -> tuple[dict, dict]:
        issue, origin = grp["issue"][:], grp["origin"][:]
        meta_cols = read_names(src, split, out, inputs_hash, extra)
        return ({"entry": meta_cols.entry.tolist(), "instance_token": meta_cols.instance_token.tolist(),
                 "sample_token": meta_cols.sample_token.tolist(), "scene_name": meta_cols.scene_name.tolist(),
                 "map_name": meta_cols.map_name.tolist(), "split": [split] * n,
                 "x": origin[:, 0], "y": origin[:, 1], "yaw": origin[:, 2], "row": np.arange(n, dtype=np.int64),
                 "shard": (np.arange(n) // s).astype(np.int32), "map_ok": issue == 0,
                 "map_issue": [MAP_ISSUES[c] for c in issue]},
                {"stage": "render", "split": split, "store_id": grp.attrs["store_id"]})

    runner = None if scheduler is None else cluster.runner(scheduler, scheduler_timeout_s, f"render {split}",
                                                           f"render-{split}-{inputs_hash}", progress,
                                                           lambda r: len(r[1]))
    plan = Plan(n, s, lambda p: _create_store(p, n, df_meta["dims"], cfg, attrs), task, _write_shard,
                lambda r: len(r[1]), index, runner)
    res = shard_stage.run(stage, plan, workers, progress, overwrite, limit_shards)
    rendered = sum(len(issue) for _, issue in res["results"])
    if not res["complete"]:
        return {"split": split, "written": rendered, "complete": False, "path": res["path"],
                "elapsed": time.perf_counter() - t0}
    issue = readers.open_group(stage.final)["issue"][:]
    counts = {c: int((issue == i).sum()) for i, c in enumerate(MAP_ISSUES) if c}
    return {"split": split, "written": rendered, "complete": True, "path": stage.final, "samples": n,
            "flagged": counts, "bytes": res["bytes"], "elapsed": time.perf_counter() - t0,
            "dropped": dropped_polygons(sorted(set(mnames)))}


def dropped_polygons(names: list[str]) -> dict[str, dict[str, list]]:
    """map -> layer -> [count, area m^2] of the invalid polygons each loaded map left out (none: not listed)."""
    return {name: dict(loaded_map(name).dropped) for name in names if loaded_map(name).dropped}


def _store_attrs(cfg: RenderConfig, split: str, n: int, df_meta: dict, inputs_hash: str) -> dict:
    """The store's attributes (schemas/render_store.json): what it holds and what made it; complete
    turns true when the last shard is in."""
    s = cfg.shard_samples
    return {"schema": "render_store", "schema_version": schemas.load_doc("render_store")["version"],
            "code_version": __version__, "config": cfg.to_dict(), "layer_names": list(cfg.layers),
            "px_per_m": cfg.px_per_m, "extent_m": cfg.extent_m, "out_px": cfg.out_px, "split": split,
            # where the agent's centre lands in a chunk: what augmentation turns about (the trainer draws nothing)
            "centre_px": list(centre_index(cfg.extent_m, cfg.px_per_m, cfg.out_px)),
            "n": n, "shard_samples": s, "chunk_samples": min(cfg.chunk_samples, s), "map_source": cfg.map_source,
            "stats": df_meta["stats"], "dims": df_meta["dims"],
            "map_issues": list(MAP_ISSUES), "inputs_hash": inputs_hash, "store_id": uuid.uuid4().hex,
            "codec": f"zstd level {cfg.codec_level} + crc32c", "complete": False}

