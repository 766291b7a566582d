"""`capsprep input-representation`: the devkit's own input representation of every rendered sample, for
MTP and CoverNet.

Each sample gets `InputRepresentation(StaticLayerRasterizer, AgentBoxesWithFadedHistory, Rasterizer)`
exactly as the devkit makes it (agent-centred, heading-up, RGB), stored as [N, 3, H, W] uint8 in
`raster/<split>.zarr`, beside the devkit's agent state vector (velocity, acceleration, heading change
rate from `PredictHelper`). Rows are the render store's rows, in its order, with its flags: the
raster store is written by the same shard-stage engine as render (`store/shard_stage.py`), so it is
parallel, resumable and atomic like render, and its index is a copy of render's.
"""

from __future__ import annotations

import contextlib
import functools
import io
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from unittest import mock

import numpy as np
import zarr
from zarr.codecs import Crc32cCodec, ZstdCodec

from capsprep import schemas
from capsprep.pipeline import __version__
from capsprep.pipeline.config import InputRepresentationConfig
from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.splits import check_split
from capsprep.pipeline.store import cluster, dataset, parquet, shard_stage
from capsprep.pipeline.store.commit import Partial, commit_shard
from capsprep.pipeline.store.readers import open_store, read_rows
from capsprep.pipeline.store.shard_stage import Plan, ShardStage

ARRAYS = ("agent_state", "target", "origin", "issue", "raster")  # commit order: the images last
_REP: dict = {}  # (dataroot, version, config) -> (InputRepresentation, PredictHelper), inherited by forks


def input_representation(dataroot, version: str, cfg: InputRepresentationConfig, map_names):
    """The devkit's InputRepresentation and PredictHelper, built once per process.

    `StaticLayerRasterizer.__init__` loads all four nuScenes maps; a dataset with fewer map files
    would fail there, so its loader is handed the maps the samples use (loaded through `devkit/door.py`,
    which turns a broken map file into one line). Everything else is the devkit's, unchanged, except
    that each map builds a polygon once: `extract_polygon` turns a polygon token into a new shapely
    Polygon from its node records on every call, and the lane query alone calls it for every lane of
    the map on every sample (~75 % of the time). Polygons are immutable, so the memo changes no pixel
    (tested against an uncached devkit instance).
    """
    from nuscenes.prediction import PredictHelper
    from nuscenes.prediction.input_representation import static_layers
    from nuscenes.prediction.input_representation.agents import AgentBoxesWithFadedHistory
    from nuscenes.prediction.input_representation.combinators import Rasterizer
    from nuscenes.prediction.input_representation.interface import InputRepresentation

    from capsprep.pipeline.devkit import door

    key = (str(Path(dataroot).resolve()), version, tuple(sorted(cfg.to_dict().items())), tuple(sorted(map_names)))
    if key not in _REP:
        with contextlib.redirect_stdout(io.StringIO()):
            helper = PredictHelper(door.open_nuscenes(Path(dataroot), version))
            maps = {name: door.open_map(Path(dataroot), name) for name in sorted(map_names)}
        for m in maps.values():
            m.explorer.extract_polygon = functools.lru_cache(maxsize=None)(m.explorer.extract_polygon)
        field = dict(resolution=cfg.resolution, meters_ahead=cfg.meters_ahead, meters_behind=cfg.meters_behind,
                     meters_left=cfg.meters_left, meters_right=cfg.meters_right)
        with mock.patch.object(static_layers, "load_all_maps", lambda helper, verbose=False: maps):
            static = static_layers.StaticLayerRasterizer(helper, **field)
        agents = AgentBoxesWithFadedHistory(helper, seconds_of_history=cfg.seconds_of_history, **field)
        _REP.clear()
        _REP[key] = (InputRepresentation(static, agents, Rasterizer()), helper)
    return _REP[key]


def agent_state(helper, instance: str, sample: str) -> np.ndarray:
    """The devkit's agent state vector [velocity, acceleration, heading change rate] (NaN without history)."""
    return np.array([helper.get_velocity_for_agent(instance, sample),
                     helper.get_acceleration_for_agent(instance, sample),
                     helper.get_heading_change_rate_for_agent(instance, sample)], np.float32)


def _raster_rows(rep, helper, data: dict, size: tuple[int, int]) -> dict[str, np.ndarray]:
    n = len(data["instance"])
    images = np.zeros((n, 3, *size), np.uint8)
    state = np.full((n, 3), np.nan, np.float32)
    for k, (inst, samp) in enumerate(zip(data["instance"], data["sample"])):
        try:
            img = rep.make_input_representation(inst, samp)
            state[k] = agent_state(helper, inst, samp)
        except Exception as e:  # a flagged sample (NaN pose, off the map) may break the devkit: it stays zero
            if data["issue"][k] == 0:
                raise CapsprepError(f"the devkit could not rasterise {inst}_{samp}: {type(e).__name__}: {e}") from None
            continue
        images[k] = img.transpose(2, 0, 1)
    return {"raster": images, "agent_state": state, "target": data["target"], "origin": data["origin"],
            "issue": data["issue"]}


@dataclass(frozen=True)
class RasterTask:
    """One shard's work, whole: a worker rebuilds the devkit's input representation from it (once per process;
    forked workers inherit the parent's), so a Dask worker needs only the dataroot and OUT at the same paths."""

    shard: int
    lo: int  # the shard's first row
    data: dict  # its rows: instance and sample tokens, and the render store's target, origin and issue
    partial: Partial
    dataroot: Path
    version: str
    cfg: InputRepresentationConfig
    map_names: tuple[str, ...]  # the maps of the whole split (one representation serves every shard)


def _write_shard(task: RasterTask) -> tuple[int, int]:
    task.partial.check_visible()
    rep, helper = input_representation(task.dataroot, task.version, task.cfg, task.map_names)
    arrays = _raster_rows(rep, helper, task.data, tuple(task.partial.group()["raster"].shape[2:]))
    commit_shard(task.partial, task.shard, task.lo, arrays, ARRAYS)
    return task.shard, len(arrays["issue"])


def _create_store(path: Path, n: int, size: tuple[int, int], f: int, cfg: InputRepresentationConfig,
                  attrs: dict) -> None:
    s = cfg.shard_samples
    group = zarr.open_group(path, mode="w", attributes=attrs)
    comp = [ZstdCodec(level=cfg.codec_level), Crc32cCodec()]
    group.create_array("raster", shape=(n, 3, *size), dtype="uint8", chunks=(1, 3, *size), shards=(s, 3, *size),
                       compressors=comp, fill_value=0, **schemas.array_meta("raster_store", "raster"))
    for name, shape, dtype in (("agent_state", (3,), "float32"), ("target", (f, 2), "float32"),
                               ("origin", (3,), "float64"), ("issue", (), "int8")):
        group.create_array(name, shape=(n, *shape), dtype=dtype, chunks=(s, *shape), compressors=comp, fill_value=0,
                           **schemas.array_meta("raster_store", name))


def run_input_representation(dataroot, version: str, out, split: str, cfg: InputRepresentationConfig,
                             workers: int = 1, overwrite: bool = False, limit_shards: int | None = None,
                             progress: bool = True, scheduler: str | None = None,
                             scheduler_timeout_s: float = cluster.TIMEOUT_S) -> dict:
    """The devkit's raster for every row of render/<split>.zarr. `limit_shards`: stop early (tests resumption).
    `scheduler`: the shard tasks on a Dask cluster (`cluster.py`) instead of `workers` forks."""
    t0 = time.perf_counter()
    if scheduler is not None:
        cluster.parse(scheduler)  # a malformed address fails before any work
    check_split(version, split)
    rgrp, index = open_store(out, split)
    dataset.claim(out, dataroot, version)
    inputs_hash = parquet.file_digest(extra={"config": cfg.to_dict(), "code": __version__,
                                             "render": rgrp.attrs["inputs_hash"], "render_id": rgrp.attrs["store_id"]})
    stage = ShardStage("raster", out, split, inputs_hash)
    if stage.up_to_date(overwrite):
        return {"split": split, "written": None, "path": stage.final, "elapsed": time.perf_counter() - t0}
    n = len(index)
    cols = {"instance": index.instance_token.to_numpy(), "sample": index.sample_token.to_numpy(),
            **{k: read_rows(rgrp, k, 0, n) for k in ("target", "origin", "issue")}}
    if progress:
        print(f"loading the devkit's tables and maps ({', '.join(sorted(index.map_name.unique()))}) ...", flush=True)
    map_names = tuple(sorted(index.map_name.unique()))
    rep, _ = input_representation(dataroot, version, cfg, map_names)
    first = int(np.flatnonzero(cols["issue"] == 0)[0]) if (cols["issue"] == 0).any() else 0
    size = rep.make_input_representation(cols["instance"][first], cols["sample"][first]).shape[:2]

    s = cfg.shard_samples
    attrs = {"schema": "raster_store", "schema_version": schemas.load_doc("raster_store")["version"],
             "code_version": __version__, "config": cfg.to_dict(), "resolution_m_per_px": cfg.resolution,
             "image_size": list(size), "split": split, "n": n, "shard_samples": s,
             "render_store_id": rgrp.attrs["store_id"], "render_inputs_hash": rgrp.attrs["inputs_hash"],
             "stats": rgrp.attrs["stats"], "dims": rgrp.attrs["dims"], "map_issues": rgrp.attrs["map_issues"],
             "inputs_hash": inputs_hash, "store_id": uuid.uuid4().hex,
             "codec": f"zstd level {cfg.codec_level} + crc32c", "complete": False}
    f = int(rgrp.attrs["dims"]["F"])

    def index_of(grp) -> tuple[dict, dict]:  # the render store's rows, the raster store's identity
        return ({c: index[c].to_numpy() for c in index.columns},
                {"stage": "raster", "split": split, "store_id": grp.attrs["store_id"],
                 "render_store_id": rgrp.attrs["store_id"]})

    root = Path(dataroot).resolve()
    runner = None if scheduler is None else cluster.runner(scheduler, scheduler_timeout_s,
                                                           f"input-representation {split}",
                                                           f"raster-{split}-{inputs_hash}", progress, lambda r: r[1])
    plan = Plan(n, s, lambda p: _create_store(p, n, size, f, cfg, attrs),
                lambda i, lo, hi, partial: RasterTask(i, lo, {k: v[lo:hi] for k, v in cols.items()}, partial, root,
                                                      version, cfg, map_names),
                _write_shard, lambda r: r[1], index_of, runner)
    res = shard_stage.run(stage, plan, workers, progress, overwrite, limit_shards)
    written = sum(r[1] for r in res["results"])
    if not res["complete"]:
        return {"split": split, "written": written, "complete": False, "path": res["path"],
                "elapsed": time.perf_counter() - t0}
    return {"split": split, "written": written, "complete": True, "path": stage.final, "samples": n, "size": size,
            "bytes": res["bytes"], "elapsed": time.perf_counter() - t0}


