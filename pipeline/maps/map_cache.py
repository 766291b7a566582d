"""Per-map raster cache: each map's layers drawn once on a global lattice, then every chunk is a crop.

`OUT/map_cache/<map>-<key>.zarr` holds one map's layers as [H, W, L] uint8 coverage in zstd-compressed
512 x 512 tiles (`tiles.py`: ~300x smaller than the raw raster; a crop decodes only the tiles under it,
kept decoded in a bounded per-process cache), and `<map>-<key>.json` beside it says what it is: the
lattice, the canvas, the layers, the map file's sha256, the resolution and the code version, which make
the key, and a CRC32 of the store's files. The sidecar is written last, by rename, so a cache without
one does not exist. Stale (another key) caches are never read; a damaged one (short, or its CRC
differs) is rebuilt with a one-line note.

A map is drawn in square tiles of TILE_PX, each written as whole shards: no allocation is bigger than a tile.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import sys
import time
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from capsprep.pipeline import __version__
from capsprep.pipeline.errors import CapsprepError, located
from capsprep.pipeline.geometry import inside_canvas
from capsprep.pipeline.layers import LINE_WIDTH_M, is_line
from capsprep.pipeline.maps import tiles
from capsprep.pipeline.maps.mapindex import layer_polygons, map_canvas, polygon_rings
from capsprep.pipeline.maps.raster import Lattice, rasterise_tile
from capsprep.pipeline.store import layout, location
from capsprep.pipeline.store.atomic import rename_into_place, tmp_dir, write_text

# Bumped whenever the raster convention or the build changes: old caches then miss and are rebuilt.
CACHE_VERSION = 2  # 2: compressed tiles (1: a raw memory-mapped .store, ~300x the size)
TILE_PX = tiles.SHARD  # drawn a shard at a time: 4 MB per layer


@dataclass
class MapRaster:
    """One map's layers as a read-only [H, W, L] uint8 raster (compressed tiles) on `lattice`."""

    name: str
    layers: tuple[str, ...]
    lattice: Lattice
    canvas: tuple[float, float]  # map extent (width, height) in metres, from canvas_edge
    pixels: tiles.TiledLayers  # [rows, cols] slices give [h, w, L] uint8 windows
    dropped: dict | None = None  # layer -> [count, area m^2] of the invalid polygons left out

    def inside_extent(self, xy: np.ndarray) -> np.ndarray:
        return inside_canvas(xy, self.canvas)


def map_file(dataroot, name: str) -> Path:
    return Path(dataroot) / "maps" / "expansion" / f"{name}.json"


def file_sha256(path: Path) -> str:
    if not path.is_file():
        raise CapsprepError(f"map expansion file {path} is missing (map expansion pack v1.3)")
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def key_of(dataroot, name: str, layers: tuple[str, ...], ppm: float, line_width_m: float = LINE_WIDTH_M) -> str:
    """The cache key of a map as the dataroot holds it now: what a worker on a host without the dataroot is
    given with its task (it then needs no map file)."""
    return cache_key(file_sha256(map_file(dataroot, name)), tuple(layers), ppm, line_width_m)


def cache_key(map_sha: str, layers: tuple[str, ...], ppm: float, line_width_m: float = LINE_WIDTH_M) -> str:
    what = {"map": map_sha, "layers": list(layers), "ppm": ppm, "cache": CACHE_VERSION, "code": __version__,
            **_width(layers, line_width_m)}
    return hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()[:16]


def _files(store: Path) -> list[Path]:
    return sorted(p for p in store.rglob("*") if p.is_file()) if store.is_dir() else []


def _crc32(store: Path) -> int:
    """One CRC32 over the store's files (names and contents), in a fixed order."""
    crc = 0
    for p in _files(store):
        crc = zlib.crc32(str(p.relative_to(store)).encode(), crc)
        with open(p, "rb") as f:
            for block in iter(lambda: f.read(1 << 24), b""):
                crc = zlib.crc32(block, crc)
    return crc


def _bytes(store: Path) -> int:
    return sum(p.stat().st_size for p in _files(store))


def _paths(cache: Path, name: str, key: str) -> tuple[Path, Path]:
    return cache / f"{name}-{key}.zarr", cache / f"{name}-{key}.json"


def _check(store: Path, side: Path, key: str) -> tuple[dict | None, str]:
    """(sidecar, "") when the cache is whole, else (None, why it is not)."""
    if not side.is_file():
        return None, "missing"
    try:
        meta = json.loads(side.read_text())
    except (OSError, json.JSONDecodeError):
        return None, "its sidecar is unreadable"
    if meta.get("key") != key:
        return None, "it was made from another map file, layer set, resolution or code version"
    if not store.is_dir() or _bytes(store) != meta.get("bytes"):
        return None, f"{store.name} is cut short or missing"
    if _crc32(store) != meta.get("crc32"):
        return None, f"{store.name} does not match its checksum"
    return meta, ""


def _width(layers, line_width_m: float) -> dict:
    """{"line_width_m": w} when a line layer is drawn, else nothing: a polygon-only cache keeps its key and
    sidecar as they were."""
    return {"line_width_m": line_width_m} if any(is_line(n) for n in layers) else {}


def build(nmap, layers: tuple[str, ...], ppm: float, store: Path, progress: bool = True,
          line_width_m: float = LINE_WIDTH_M) -> dict:
    """Draw every layer of `nmap` on one lattice, tile by tile, into the tiled store `store` (a fresh path)."""
    import shapely
    from shapely.geometry import box

    canvas = map_canvas(nmap)  # refused before anything the size of the canvas is allocated
    polys, dropped = {}, {}
    for layer in layers:
        polys[layer] = layer_polygons(nmap, layer, dropped, line_width_m)
    every = [p for ps in polys.values() for p in ps]
    b = shapely.total_bounds(every) if every else np.zeros(4)
    bounds = (min(0.0, b[0]), min(0.0, b[1]), max(canvas[0], b[2]), max(canvas[1], b[3]))
    lat = Lattice.covering(bounds, ppm)
    trees = {layer: (shapely.STRtree(ps), [polygon_rings(p) for p in ps]) for layer, ps in polys.items()}
    out = tiles.create(store, lat.height, lat.width, len(layers))
    todo = [(r, c) for r in range(0, lat.height, TILE_PX) for c in range(0, lat.width, TILE_PX)]
    from capsprep.pipeline.progress import bar as progress_bar

    with progress_bar(len(todo), f"map raster {nmap.map_name}", "tile", progress, leave=False) as tick:
        for r0, c0 in todo:
            h, w = min(TILE_PX, lat.height - r0), min(TILE_PX, lat.width - c0)
            x0, y1 = (lat.col0 + c0) / ppm, (lat.row0 - r0) / ppm
            near = box(x0 - 1 / ppm, y1 - (TILE_PX + 1) / ppm, x0 + (TILE_PX + 1) / ppm, y1 + 1 / ppm)
            block = None
            for i, layer in enumerate(layers):
                tree, rings = trees[layer]
                hit = np.sort(tree.query(near))
                if len(hit):
                    block = np.zeros((h, w, len(layers)), np.uint8) if block is None else block
                    block[:, :, i] = rasterise_tile([rings[k] for k in hit], lat, r0, c0, TILE_PX)[:h, :w]
            if block is not None:  # an empty tile is never written: it reads as the fill value, 0
                out[r0:r0 + h, c0:c0 + w] = block
            tick.update()
    return {"lattice": [lat.ppm, lat.col0, lat.row0, lat.height, lat.width], "canvas": list(canvas),
            "dropped": dropped}


def is_built(dataroot, out, name: str, layers: tuple[str, ...], ppm: float,
             line_width_m: float = LINE_WIDTH_M) -> bool:
    """Whether a folder OUT's cache of this map is whole and current (what `open_map_raster` would not rebuild)."""
    key = cache_key(file_sha256(map_file(dataroot, name)), tuple(layers), ppm, line_width_m)
    return _check(*_paths(layout.map_cache(out), name, key), key)[0] is not None


def open_map_raster(dataroot, out, name: str, layers: tuple[str, ...], ppm: float, progress: bool = True,
                    open_map=None, build: bool = True, key: str | None = None,
                    line_width_m: float = LINE_WIDTH_M) -> MapRaster:
    """The cached raster of one map, built (or rebuilt) first when it is missing, stale or damaged.

    :param open_map: how to load the devkit map when a build is needed (default `nusc.open_map`).
    :param build: False on a cluster's workers: the client built the cache, so a worker that does not
        find it whole does not see the shared output folder (it never rebuilds it per task).
    :param key: the cache key, when the client gave it (`key_of`): the map file is then not read.
    """
    remote = location.is_remote(out)
    cache = layout.local_cache(out, "map_cache") if remote else layout.map_cache(out)
    src = map_file(dataroot, name)
    key = key or cache_key(file_sha256(src), tuple(layers), ppm, line_width_m)
    store, side = _paths(cache, name, key)
    meta, why = _check(store, side, key)
    if meta is None and remote:  # this host's copy of the bucket's cache, fetched once and checked
        meta, why = _fetch(out, cache, name, key)
    if meta is None and not build:
        import socket

        where = f"{layout.map_cache(out)}" if remote else f"{store}"
        raise CapsprepError(f"worker {socket.gethostname()}: map cache {where} is {why}: the workers must see the "
                            f"output folder at the same path (a shared filesystem), or write to a bucket")
    if meta is None:
        if why != "missing":
            print(f"map cache {store}: {why}; rebuilding it", file=sys.stderr, flush=True)
        meta = _rebuild(dataroot, cache, name, key, layers, ppm, src, progress, open_map, line_width_m)
        if remote:
            _publish(out, cache, name, key)
    lat = Lattice(*meta["lattice"][:1], *(int(v) for v in meta["lattice"][1:]))
    pixels = tiles.TiledLayers(store)
    if pixels.shape != (lat.height, lat.width, len(layers)):
        raise CapsprepError(f"map cache {store} has shape {pixels.shape}, its sidecar says otherwise: delete it")
    return MapRaster(name, tuple(layers), lat, tuple(meta["canvas"]), pixels, meta.get("dropped", {}))


def _fetch(out, cache: Path, name: str, key: str) -> tuple[dict | None, str]:
    """The bucket's cache of this map into this host's cache folder, checked against its sidecar (CRC32)."""
    fs, root = location.filesystem(str(layout.map_cache(out)))
    store, side = _paths(cache, name, key)
    if not fs.isfile(f"{root}/{side.name}"):
        return None, "missing"
    cache.mkdir(parents=True, exist_ok=True)
    tmp = tmp_dir(store)
    try:
        fs.get(f"{root}/{store.name}/", str(tmp), recursive=True)
        shutil.rmtree(store, ignore_errors=True)
        rename_into_place(tmp, store)
        write_text(side, fs.cat_file(f"{root}/{side.name}").decode())  # last, as in a build
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return _check(store, side, key)


def _publish(out, cache: Path, name: str, key: str) -> None:
    """This host's new cache into the bucket: the tiles first, the sidecar (what makes it exist) last."""
    fs, root = location.filesystem(str(layout.map_cache(out)))
    store, side = _paths(cache, name, key)
    for f in _files(store):
        fs.put_file(str(f), f"{root}/{store.name}/{f.relative_to(store).as_posix()}")
    fs.put_file(str(side), f"{root}/{side.name}")


def _prune(cache: Path, name: str, key: str, layers: list[str], ppm: float, width: float | None) -> None:
    """Remove this map's caches for the same layers and resolution under another key (an older map
    file or code): stale for good. Other resolutions and layer sets stay (ablations share the cache)."""
    for side in cache.glob(f"{name}-*.json"):
        try:
            meta = json.loads(side.read_text())
        except (OSError, json.JSONDecodeError):
            meta = {"layers": layers, "px_per_m": ppm, "line_width_m": width}
        if side.stem != f"{name}-{key}" and meta.get("layers") == layers and meta.get("px_per_m") == ppm \
                and meta.get("line_width_m") == width:
            side.unlink(missing_ok=True)
            side.with_suffix(".store").unlink(missing_ok=True)  # a cache of version 1
            shutil.rmtree(side.with_suffix(".zarr"), ignore_errors=True)


def _rebuild(dataroot, cache: Path, name: str, key: str, layers, ppm: float, src: Path, progress: bool,
             open_map, line_width_m: float) -> dict:
    if open_map is None:
        from capsprep.pipeline.devkit.door import open_map
    t0 = time.perf_counter()
    store, side = _paths(cache, name, key)
    cache.mkdir(parents=True, exist_ok=True)
    tmp = tmp_dir(store)  # a fresh path of ours: tiles.create makes the store inside it
    try:
        nmap = open_map(Path(dataroot), name)
        meta = build(nmap, tuple(layers), ppm, tmp, progress, line_width_m)
        meta.update({"key": key, "map": name, "map_file": str(src), "map_sha256": file_sha256(src),
                     "layers": list(layers), "px_per_m": ppm, "cache_version": CACHE_VERSION,
                     **_width(layers, line_width_m),
                     "code_version": __version__, "bytes": _bytes(tmp), "crc32": _crc32(tmp),
                     "raw_bytes": int(np.prod(meta["lattice"][3:]) * len(layers)),
                     "seconds": round(time.perf_counter() - t0, 3)})
        shutil.rmtree(store, ignore_errors=True)  # a damaged store under this key
        rename_into_place(tmp, store)
        write_text(side, json.dumps(meta, indent=1))  # the sidecar, last, is what makes the cache exist
    except OSError as e:
        raise located(e, store) from e
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    _prune(cache, name, key, list(layers), ppm, meta.get("line_width_m"))
    if progress:  # a line of its own: the stage's "loaded maps" line follows
        print(f"map raster {name}: {meta['lattice'][3]}x{meta['lattice'][4]} px x {len(layers)} layers, "
              f"{meta['bytes'] / 1e6:.2f} MB ({meta['raw_bytes'] / 1e6:.0f} MB raw), {meta['seconds']:.1f} s "
              f"-> {store}", flush=True)
    return meta
