"""`capsprep crops`: map crops with no trajectory, to pretrain the map encoder on (issue 37).

The poses are every lane and lane connector of each map, discretised along its centre line by the devkit
(`discretize_lanes`); `crops` of them are drawn uniformly over all the maps, each moved by a seeded jitter.
Each crop is drawn by render's own `render_sample` from the same map cache, so that a crop and a training
chunk differ only in where they are centred. One store per OUT, written beside its place and renamed in whole:
a rerun with the same maps, configs and code is up to date, and another config replaces it only with
--overwrite (and only a crops store of ours).
"""

from __future__ import annotations

import hashlib
import json
import time
import uuid
from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import Crc32cCodec, ZstdCodec

from capsprep import schemas
from capsprep.pipeline import __version__
from capsprep.pipeline.config import CropsConfig, RenderConfig
from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.maps import map_cache
from capsprep.pipeline.maps.raster import centre_index
from capsprep.pipeline.progress import bar
from capsprep.pipeline.stages import render
from capsprep.pipeline.store import layout, location, readers
from capsprep.pipeline.store.atomic import atomic_dir

CHUNK = 256  # crops per compressed chunk, and per step of the drawing loop


def lane_poses(nmap, step_m: float) -> np.ndarray:
    """[K, 3] poses (x, y, yaw) every `step_m` along the centre lines of the map's lanes and lane connectors."""
    tokens = [r["token"] for r in (*nmap.lane, *nmap.lane_connector)]
    poses = [p for ps in nmap.discretize_lanes(tokens, step_m).values() for p in ps]
    return np.asarray(poses, np.float64).reshape(-1, 3)


def usable(poses: np.ndarray, inside) -> np.ndarray:
    """The poses that can be cropped: finite, and inside the map's extent (`inside`: [K, 2] -> [K] bool)."""
    ok = np.isfinite(poses).all(axis=1)
    ok[ok] = inside(poses[ok, :2])
    return poses[ok]


def draw_poses(pools: list[np.ndarray], n: int, seed: int, jitter_m: float,
               yaw_jitter_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """(map index [n] int8, poses [n, 3]): n of all the pools' poses, uniformly and with replacement, each
    moved by up to `jitter_m` in x and y and turned by up to `yaw_jitter_deg`. Ordered by map, then pose."""
    sizes = np.array([len(p) for p in pools], np.int64)
    ends = np.cumsum(sizes)
    rng = np.random.default_rng(seed)
    pick = np.sort(rng.integers(0, ends[-1], n))
    which = np.searchsorted(ends, pick, side="right")
    poses = np.stack([pools[m][i] for m, i in zip(which, pick - (ends - sizes)[which])])
    poses[:, :2] += rng.uniform(-jitter_m, jitter_m, (n, 2))
    yaw = poses[:, 2] + np.deg2rad(rng.uniform(-yaw_jitter_deg, yaw_jitter_deg, n))
    poses[:, 2] = (yaw + np.pi) % (2 * np.pi) - np.pi
    return which.astype(np.int8), poses


def inputs_hash(dataroot, names: list[str], cfg: CropsConfig, rcfg: RenderConfig) -> str:
    """What the store is a function of: the map files, both configs and the code version."""
    what = {"maps": {n: map_cache.file_sha256(map_cache.map_file(dataroot, n)) for n in names},
            "crops": cfg.to_dict(), "render": rcfg.to_dict(), "code": __version__}
    return hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()[:16]


def map_names(dataroot, cfg: CropsConfig) -> list[str]:
    """The maps asked for, or every map of the dataroot's map expansion; refused in one line when one is missing."""
    from capsprep.pipeline.devkit.door import MAP_NAMES

    names = list(cfg.maps) or [n for n in MAP_NAMES if map_cache.map_file(dataroot, n).is_file()]
    if not names:
        raise CapsprepError(f"{Path(dataroot) / 'maps' / 'expansion'} holds no map: nothing to crop")
    for n in names:
        if n not in MAP_NAMES:
            raise CapsprepError(f"--maps: unknown map {n!r}; nuScenes maps are {', '.join(MAP_NAMES)}")
        if not map_cache.map_file(dataroot, n).is_file():
            raise CapsprepError(f"--maps: {map_cache.map_file(dataroot, n)} is missing")
    return sorted(set(names))


def _existing(final: Path, digest: str, overwrite: bool) -> bool:
    """True when `final` is an up-to-date crops store; refuses a stale one without --overwrite, and any folder
    that is not a crops store of ours even with it."""
    if not final.exists():
        return False
    try:
        attrs = dict(readers.open_group(final).attrs)
    except Exception:
        attrs = {}
    if attrs.get("schema") != "crops_store":
        raise CapsprepError(f"{final} is there and is not a crops store of capsprep's: move it away (never replaced)")
    if attrs.get("inputs_hash") == digest and attrs.get("complete") and not overwrite:
        return True
    if not overwrite:
        raise CapsprepError(f"{final} holds crops of other maps, configs or code: --overwrite to replace it")
    return False


def run_crops(dataroot, out, cfg: CropsConfig, rcfg: RenderConfig, overwrite: bool = False,
              progress: bool = True) -> dict:
    """Write OUT/crops/map_crops.zarr. Returns the summary (written None: it was up to date)."""
    from capsprep.pipeline.devkit import door

    t0 = time.perf_counter()
    if location.is_remote(out):
        raise CapsprepError("capsprep crops writes into a folder: --out must not be an object store")
    final = Path(layout.crops(out))
    names = map_names(dataroot, cfg)
    digest = inputs_hash(dataroot, names, cfg, rcfg)
    if _existing(final, digest, overwrite):
        return {"written": None, "path": final, "elapsed": time.perf_counter() - t0}
    render.load_maps(dataroot, names, rcfg, out, progress)
    pools, left_out = [], {}
    for name in names:
        poses = lane_poses(door.open_map(Path(dataroot), name), cfg.lane_step_m)
        kept = usable(poses, render.loaded_map(name).inside_extent)
        pools.append(kept)
        left_out[name] = len(poses) - len(kept)
    if not sum(len(p) for p in pools):
        raise CapsprepError(f"the maps {', '.join(names)} have no lane inside their extent: nothing to crop")
    which, poses = draw_poses(pools, cfg.crops, cfg.seed, cfg.jitter_m, cfg.yaw_jitter_deg)
    keep = render.stored(rcfg)
    size_wlh = np.array([cfg.agent_wl_m[0], cfg.agent_wl_m[1], 1.7])
    n, nl, p = cfg.crops, len(rcfg.layers), rcfg.out_px
    attrs = {"schema": "crops_store", "schema_version": schemas.load_doc("crops_store")["version"],
             "code_version": __version__, "layer_names": list(rcfg.layers), "maps": names,
             "centre_px": list(centre_index(rcfg.extent_m, rcfg.px_per_m, p)), "px_per_m": rcfg.px_per_m,
             "extent_m": rcfg.extent_m, "out_px": p, "n": n, "dims": {}, "crops_config": cfg.to_dict(),
             "render_config": rcfg.to_dict(), "inputs_hash": digest, "store_id": uuid.uuid4().hex, "complete": False}
    with atomic_dir(final, overwrite=True) as tmp:
        grp = zarr.open_group(tmp, mode="w", attributes=attrs)
        comp = [ZstdCodec(level=rcfg.codec_level), Crc32cCodec()]
        layers = grp.create_array("layers", shape=(n, nl, p, p), dtype="uint8", chunks=(CHUNK, nl, p, p),
                                  compressors=comp, fill_value=0, **schemas.array_meta("crops_store", "layers"))
        grp.create_array("origin", shape=(n, 3), dtype="float64", chunks=(n, 3), compressors=comp,
                         **schemas.array_meta("crops_store", "origin"))[:] = poses
        grp.create_array("map", shape=(n,), dtype="int8", chunks=(n,), compressors=comp,
                         **schemas.array_meta("crops_store", "map"))[:] = which
        with bar(n, "crops", "crop", progress) as pb:
            for lo in range(0, n, CHUNK):
                hi = min(n, lo + CHUNK)
                block = np.zeros((hi - lo, nl, p, p), np.uint8)
                for k in range(lo, hi):
                    m = render.loaded_map(names[which[k]])
                    drawn = render.render_sample(m, poses[k:k + 1, :2], poses[k:k + 1, 2], size_wlh, rcfg)
                    block[k - lo] = drawn[0, keep]
                layers[lo:hi] = block
                pb.update(hi - lo)
        grp.attrs["complete"] = True
    size = sum(f.stat().st_size for f in final.rglob("*") if f.is_file())
    return {"written": n, "path": final, "per_map": {name: int((which == i).sum()) for i, name in enumerate(names)},
            "left_out": left_out, "layers": list(rcfg.layers), "bytes": size, "elapsed": time.perf_counter() - t0}
