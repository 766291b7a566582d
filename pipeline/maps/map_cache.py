"""Per-map raster cache: each map's layers drawn once on a global lattice, then every chunk is a crop.

`OUT/map_cache/<map>-<key>.npy` holds one map's layers as [H, W, L] uint8 (0 / 255, a `.npy` that
is memory-mapped, so forked render workers and Dask workers on one machine share its pages), and
`<map>-<key>.json` beside it says what it is: the lattice, the canvas, the layers, the map file's
sha256, the resolution and the code version, which make the key, and a CRC32 of the `.npy`.
The sidecar is written last, by rename, so a cache without one does not exist. Stale (another key)
caches are never read; a damaged one (short, or its CRC differs) is rebuilt with a one-line note.

A map is drawn in square tiles into the memory-mapped file: no allocation is bigger than a tile.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline import __version__
from pipeline.errors import CapsprepError, located
from pipeline.maps.raster import Lattice, rasterise_tile
from pipeline.store import layout

# Bumped whenever the raster convention or the build changes: old caches then miss and are rebuilt.
CACHE_VERSION = 1
TILE_PX = 2048  # 4 MB per layer tile


@dataclass
class MapRaster:
    """One map's layers as a read-only [H, W, L] array (memory-mapped) on `lattice`."""

    name: str
    layers: tuple[str, ...]
    lattice: Lattice
    canvas: tuple[float, float]  # map extent (width, height) in metres, from canvas_edge
    pixels: np.ndarray

    def inside_extent(self, xy: np.ndarray) -> np.ndarray:
        return (xy[..., 0] >= 0) & (xy[..., 1] >= 0) & (xy[..., 0] <= self.canvas[0]) & (xy[..., 1] <= self.canvas[1])


def map_file(dataroot, name: str) -> Path:
    return Path(dataroot) / "maps" / "expansion" / f"{name}.json"


def file_sha256(path: Path) -> str:
    if not path.is_file():
        raise CapsprepError(f"map expansion file {path} is missing (map expansion pack v1.3)")
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def cache_key(map_sha: str, layers: tuple[str, ...], ppm: float) -> str:
    blob = json.dumps({"map": map_sha, "layers": list(layers), "ppm": ppm, "cache": CACHE_VERSION,
                       "code": __version__}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _crc32(path: Path) -> int:
    crc = 0
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 24), b""):
            crc = zlib.crc32(block, crc)
    return crc


def _paths(cache: Path, name: str, key: str) -> tuple[Path, Path]:
    return cache / f"{name}-{key}.npy", cache / f"{name}-{key}.json"


def _check(npy: Path, side: Path, key: str) -> tuple[dict | None, str]:
    """(sidecar, "") when the cache is whole, else (None, why it is not)."""
    if not side.is_file():
        return None, "missing"
    try:
        meta = json.loads(side.read_text())
    except (OSError, json.JSONDecodeError):
        return None, "its sidecar is unreadable"
    if meta.get("key") != key:
        return None, "it was made from another map file, layer set, resolution or code version"
    if not npy.is_file() or npy.stat().st_size != meta.get("bytes"):
        return None, f"{npy.name} is cut short or missing"
    if _crc32(npy) != meta.get("crc32"):
        return None, f"{npy.name} does not match its checksum"
    return meta, ""


def build(nmap, layers: tuple[str, ...], ppm: float, npy: Path, progress: bool = True) -> dict:
    """Draw every layer of `nmap` on one lattice, tile by tile, into `npy` (a fresh file)."""
    import shapely
    from shapely.geometry import box

    from pipeline.maps.mapindex import layer_polygons, polygon_rings

    polys = {}
    for layer in layers:
        if not hasattr(nmap, layer):
            raise CapsprepError(f"map {nmap.map_name} has no layer {layer!r}")
        polys[layer] = layer_polygons(nmap, layer)
    canvas = tuple(float(v) for v in nmap.canvas_edge)
    every = [p for ps in polys.values() for p in ps]
    b = shapely.total_bounds(every) if every else np.zeros(4)
    bounds = (min(0.0, b[0]), min(0.0, b[1]), max(canvas[0], b[2]), max(canvas[1], b[3]))
    lat = Lattice.covering(bounds, ppm)
    trees = {layer: (shapely.STRtree(ps), [polygon_rings(p) for p in ps]) for layer, ps in polys.items()}
    out = np.lib.format.open_memmap(npy, mode="w+", dtype=np.uint8, shape=(lat.height, lat.width, len(layers)))
    tiles = [(r, c) for r in range(0, lat.height, TILE_PX) for c in range(0, lat.width, TILE_PX)]
    from tqdm import tqdm

    for r0, c0 in tqdm(tiles, desc=f"map raster {nmap.map_name}", unit="tile", disable=not progress or None,
                       leave=False):
        h, w = min(TILE_PX, lat.height - r0), min(TILE_PX, lat.width - c0)
        x0, y1 = (lat.col0 + c0) / ppm, (lat.row0 - r0) / ppm
        near = box(x0 - 1 / ppm, y1 - (TILE_PX + 1) / ppm, x0 + (TILE_PX + 1) / ppm, y1 + 1 / ppm)
        for i, layer in enumerate(layers):
            tree, rings = trees[layer]
            hit = np.sort(tree.query(near))
            if len(hit):
                out[r0:r0 + h, c0:c0 + w, i] = rasterise_tile([rings[k] for k in hit], lat, r0, c0, TILE_PX)[:h, :w]
    out.flush()
    del out
    return {"lattice": [lat.ppm, lat.col0, lat.row0, lat.height, lat.width], "canvas": list(canvas)}


def open_map_raster(dataroot, out, name: str, layers: tuple[str, ...], ppm: float, progress: bool = True,
                    open_map=None, build: bool = True) -> MapRaster:
    """The cached raster of one map, built (or rebuilt) first when it is missing, stale or damaged.

    :param open_map: how to load the devkit map when a build is needed (default `nusc.open_map`).
    :param build: False on a cluster's workers: the client built the cache, so a worker that does not
        find it whole does not see the shared output folder (it never rebuilds it per task).
    """
    cache = layout.map_cache(out)
    src = map_file(dataroot, name)
    key = cache_key(file_sha256(src), tuple(layers), ppm)
    npy, side = _paths(cache, name, key)
    meta, why = _check(npy, side, key)
    if meta is None and not build:
        import socket

        raise CapsprepError(f"worker {socket.gethostname()}: map cache {npy} is {why}: the workers must see the "
                            f"output folder at the same path (a shared filesystem)")
    if meta is None:
        if why != "missing":
            print(f"map cache {npy}: {why}; rebuilding it", file=sys.stderr, flush=True)
        meta = _rebuild(dataroot, cache, name, key, layers, ppm, src, progress, open_map)
    lat = Lattice(*meta["lattice"][:1], *(int(v) for v in meta["lattice"][1:]))
    pixels = np.load(npy, mmap_mode="r").view(np.ndarray)  # the mapping stays alive through .base
    if pixels.shape != (lat.height, lat.width, len(layers)):
        raise CapsprepError(f"map cache {npy} has shape {pixels.shape}, its sidecar says otherwise: delete it")
    return MapRaster(name, tuple(layers), lat, tuple(meta["canvas"]), pixels)


def _prune(cache: Path, name: str, key: str, layers: list[str], ppm: float) -> None:
    """Remove this map's caches for the same layers and resolution under another key (an older map
    file or code): stale for good. Other resolutions and layer sets stay (ablations share the cache)."""
    for side in cache.glob(f"{name}-*.json"):
        try:
            meta = json.loads(side.read_text())
        except (OSError, json.JSONDecodeError):
            meta = {"layers": layers, "px_per_m": ppm}
        if side.stem != f"{name}-{key}" and meta.get("layers") == layers and meta.get("px_per_m") == ppm:
            side.unlink(missing_ok=True)
            side.with_suffix(".npy").unlink(missing_ok=True)


def _rebuild(dataroot, cache: Path, name: str, key: str, layers, ppm: float, src: Path, progress: bool,
             open_map) -> dict:
    if open_map is None:
        from pipeline.devkit.door import open_map
    t0 = time.perf_counter()
    npy, side = _paths(cache, name, key)
    tmp = npy.with_name(f".{npy.name}.tmp-{os.getpid()}")
    try:
        cache.mkdir(parents=True, exist_ok=True)
        nmap = open_map(Path(dataroot), name)
        meta = build(nmap, tuple(layers), ppm, tmp, progress)
        meta.update({"key": key, "map": name, "map_file": str(src), "map_sha256": file_sha256(src),
                     "layers": list(layers), "px_per_m": ppm, "cache_version": CACHE_VERSION,
                     "code_version": __version__, "bytes": tmp.stat().st_size, "crc32": _crc32(tmp),
                     "seconds": round(time.perf_counter() - t0, 3)})
        os.replace(tmp, npy)
        tmp_side = side.with_name(f".{side.name}.tmp-{os.getpid()}")
        tmp_side.write_text(json.dumps(meta, indent=1))
        os.replace(tmp_side, side)  # the sidecar, last, is what makes the cache exist
    except OSError as e:
        raise located(e, npy) from e
    finally:
        if tmp.exists():
            tmp.unlink()
    _prune(cache, name, key, list(layers), ppm)
    if progress:  # on its own line, after the stage's "loading maps ..."
        print(f"\nmap raster {name}: {meta['lattice'][3]}x{meta['lattice'][4]} px x {len(layers)} layers, "
              f"{meta['bytes'] / 1e6:.0f} MB, {meta['seconds']:.1f} s -> {npy}", flush=True)
    return meta
