"""A map's layers as compressed tiles: small on disk, and a crop decodes only the tiles under it.

The layers are mostly empty or full (91 % and 8 % of the embedded maps' pixels), so zstd packs a
512 x 512 tile of 4 layers (1 MB) into a few kB: ~300x smaller than the raw raster.
`TiledLayers` answers a 2-D slice as the [h, w, L] uint8 window a raw array would, and `planes` as its
[L, h, w] layers, from a bounded cache of decoded tiles (zarr's per-read overhead, ~4 ms, is paid once per
tile, not per crop). A decoded tile is kept layers first: a crop warps each layer alone, and a layer of a
window inside one tile is then a view that cv2 reads in place (its rows strided), with no copy.
"""

from __future__ import annotations

import itertools
from collections import OrderedDict

import numpy as np
import zarr
from zarr.codecs import Crc32cCodec, ZstdCodec

# Pixels per side of a compressed tile (zarr chunk). A 20 m chunk (63 px) lies in one 512 tile 77 % of the
# time (57 % at 256): crops from tiles then cost what crops from a raw array do (`make bench`).
TILE = 512
SHARD = 2048  # tiles are grouped in shard files of this side: one file per 64 tiles, written whole
# Decoded tiles kept per process, over all its maps (one budget: a cache per map grew with how much of
# each map a split covers, 4 city maps x 128 MB): 32 MB at 4 layers, ~1 km x 1 km of map at 3 px/m, several
# times what one shard's scenes drive over (render reads a shard's samples scene by scene).
CACHE_TILES = 32
_CACHE: OrderedDict[tuple[int, int, int], np.ndarray] = OrderedDict()  # least recently used first
# Which layers have a pixel in each tile, as a bit mask (bit k: layer k), kept for every tile seen (an int
# each): a crop skips the layers its tiles lack. Most maps draw each layer only in places; the embedded maps
# draw no dividers at all.
_LIVE: dict[tuple[int, int, int], int] = {}
_OPENED = itertools.count()  # each opening's own key: a cache rebuilt at the same path is read anew


def create(path, height: int, width: int, layers: int, level: int = 3):
    """An empty tiled array (fill 0) at `path`, a checksum on every tile."""
    return zarr.create_array(str(path), shape=(height, width, layers), dtype="uint8", chunks=(TILE, TILE, layers),
                             shards=(SHARD, SHARD, layers), compressors=[ZstdCodec(level=level), Crc32cCodec()],
                             fill_value=0)


class TiledLayers:
    """A read-only [H, W, L] uint8 raster in compressed tiles; index it with two slices (a window inside one
    tile comes back as a view of the decoded tile: read it, never write it)."""

    def __init__(self, path):
        self.array = zarr.open_array(str(path), mode="r")
        self.key = next(_OPENED)
        self.shape = tuple(self.array.shape)
        self.dtype = np.dtype(np.uint8)

    def _tile(self, i: int, j: int) -> np.ndarray:
        """Tile (i, j), decoded, as [L, h, w] (layers first)."""
        key = (self.key, i, j)
        t = _CACHE.get(key)
        if t is None:
            t = np.ascontiguousarray(np.moveaxis(self.array[i * TILE:(i + 1) * TILE, j * TILE:(j + 1) * TILE], 2, 0))
            t.flags.writeable = False
            _CACHE[key] = t
            while len(_CACHE) > CACHE_TILES:
                _CACHE.popitem(last=False)
            if key not in _LIVE:  # along each layer's row: 8x faster than down the interleaved columns
                has = t.reshape(t.shape[0], -1).any(axis=1)
                _LIVE[key] = sum(1 << k for k in np.flatnonzero(has).tolist())
        else:
            _CACHE.move_to_end(key)
        return t

    def _spans(self, rows: slice, cols: slice) -> tuple[int, int, int, int]:
        r0, r1, _ = rows.indices(self.shape[0])
        c0, c1, _ = cols.indices(self.shape[1])
        return r0, max(r0, r1), c0, max(c0, c1)

    def live(self, rows: slice, cols: slice) -> int:
        """A bit mask (bit k: layer k) of the layers with a pixel somewhere in the tiles under this window: a
        superset of those with one in the window, so a layer whose bit is 0 is all zeros there."""
        r0, r1, c0, c1 = self._spans(rows, cols)
        mask = 0
        if r1 == r0 or c1 == c0:
            return mask
        for i in range(r0 // TILE, (r1 - 1) // TILE + 1):
            for j in range(c0 // TILE, (c1 - 1) // TILE + 1):
                key = (self.key, i, j)
                if key not in _LIVE:
                    self._tile(i, j)
                mask |= _LIVE[key]
        return mask

    def planes(self, rows: slice, cols: slice) -> np.ndarray:
        """The [L, h, w] layers of this window: within one tile (most crops) a view of it, else a copy."""
        r0, r1, c0, c1 = self._spans(rows, cols)
        if r1 == r0 or c1 == c0:
            return np.empty((self.shape[2], r1 - r0, c1 - c0), np.uint8)
        i, j = r0 // TILE, c0 // TILE
        if (r1 - 1) // TILE == i and (c1 - 1) // TILE == j:
            return self._tile(i, j)[:, r0 - i * TILE:r1 - i * TILE, c0 - j * TILE:c1 - j * TILE]
        out = np.empty((self.shape[2], r1 - r0, c1 - c0), np.uint8)
        for i in range(r0 // TILE, (r1 - 1) // TILE + 1):
            for j in range(c0 // TILE, (c1 - 1) // TILE + 1):
                t = self._tile(i, j)
                y0, y1 = max(r0, i * TILE), min(r1, (i + 1) * TILE)
                x0, x1 = max(c0, j * TILE), min(c1, (j + 1) * TILE)
                out[:, y0 - r0:y1 - r0, x0 - c0:x1 - c0] = t[:, y0 - i * TILE:y1 - i * TILE,
                                                             x0 - j * TILE:x1 - j * TILE]
        return out

    def __getitem__(self, key) -> np.ndarray:
        """[h, w, L], as a raw array's slice (a view of `planes`' layers: read it, never write it)."""
        rows, cols = key if isinstance(key, tuple) else (key, slice(None))
        if not (isinstance(rows, slice) and isinstance(cols, slice)) or rows.step not in (None, 1) \
                or cols.step not in (None, 1):
            raise TypeError("TiledLayers takes [rows, cols] slices")
        return np.moveaxis(self.planes(rows, cols), 0, 2)

    def __array__(self, dtype=None, copy=None):
        out = self[:, :]
        return out if dtype is None else out.astype(dtype)
