"""Pure rasterising: polygons + pose in, uint8 layers out (the paper's sparse semantic layers).

Pixel convention, chosen to agree with the devkit's `get_map_mask`: pixel (r, c) of a raw chunk
samples the world point (x_min + c / ppm, y_max - r / ppm) ... mirrored from the devkit, whose row
index grows with +y: our row 0 is the north edge (max y), column 0 the west edge (min x).
Vertices keep sub-pixel precision (cv2.fillPoly with `shift`), where the devkit rounds them.

Two ways to a chunk, same convention: fill the polygons near it (`render_chunk`, the reference), or
cut it out of a whole-map raster drawn once on a global lattice (`Lattice`, `crop_layers`): a slice
when the chunk's pixels fall on that lattice, else a bilinear warp thresholded back to binary.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

# cv2 runs single-threaded in every capsprep process: its thread pool, once started, does not survive
# a fork (a forked render worker then waits on it for ever: seen with the map cache built in the
# parent), and on chunk-sized images its threads only fight the worker processes for the cores
# (measured: render on 2 workers 1011 -> 1540 samples/s).
cv2.setNumThreads(1)

SHIFT = 8  # fillPoly fixed-point bits: 1/256 px vertex precision
SCALE = 1 << SHIFT


def world_to_pixel(points: np.ndarray, centre: tuple[float, float], extent: float, ppm: float,
                   angle: float = 0.0) -> np.ndarray:
    """(K, 2) world points -> (K, 2) float pixel (col, row) of a north-up chunk around `centre`.

    `angle` rotates the world by -angle about the centre first (heading-up rendering).
    """
    d = points - np.asarray(centre)
    if angle:
        c, s = math.cos(-angle), math.sin(-angle)
        d = d @ np.array([[c, s], [-s, c]])
    col = (d[:, 0] + extent) * ppm
    # The devkit's row r samples y_min + r / ppm; flipped, our row i samples y_max - (i + 1) / ppm.
    row = (extent - d[:, 1]) * ppm - 1.0
    return np.stack([col, row], axis=1)


def fill_polygons(canvas: np.ndarray, rings: list[list[np.ndarray]], centre, extent: float, ppm: float,
                  angle: float = 0.0) -> None:
    """Fill polygons given as [exterior, *holes] rings (world coords) into `canvas` with 255.

    One fillPoly call per polygon: its holes stay empty (even-odd within the call) while
    overlapping polygons still add up.
    """
    for poly in rings:
        pts = [np.round(world_to_pixel(r, centre, extent, ppm, angle) * SCALE).astype(np.int32) for r in poly]
        cv2.fillPoly(canvas, pts, 255, lineType=cv2.LINE_8, shift=SHIFT)


def render_chunk(layer_rings: list[list[list[np.ndarray]]], centre: tuple[float, float], agent_yaw: float,
                 agent_lw: tuple[float, float], extent: float, ppm: float, out_px: int,
                 rotate: bool = False) -> np.ndarray:
    """[L + 1, out_px, out_px] uint8: one image per map layer, then the agent's box; 255 inside.

    :param layer_rings: per map layer, the polygons near the chunk as [exterior, *holes] rings.
    :param agent_lw: (length, width) of the agent's box in metres.
    """
    raw = int(round(2 * extent * ppm))
    angle = (agent_yaw - math.pi / 2) if rotate else 0.0  # heading-up: forward = north
    out = np.zeros((len(layer_rings) + 1, raw, raw), np.uint8)
    for i, rings in enumerate(layer_rings):
        fill_polygons(out[i], rings, centre, extent, ppm, angle)
    out[-1] = agent_boxes(np.array([centre], float), np.array([agent_yaw]), agent_lw, extent, ppm, rotate)[0]
    return to_out_px(out, out_px)


def agent_boxes(centres: np.ndarray, yaws: np.ndarray, agent_lw: tuple, extent: float, ppm: float,
                rotate: bool = False) -> np.ndarray:
    """[T, raw, raw] uint8: the agent's box in each of T chunks centred on it (all-zero where the pose
    is not finite), its corners computed for all T at once. `agent_lw`: (length, width), floats or [T] arrays.

    fillPoly paints boundary pixels (as the devkit's masks do), which grows a shape by half a
    pixel all round; the box is inset by that much so that its area is length x width.
    """
    raw = int(round(2 * extent * ppm))
    yaws = np.asarray(yaws, float)
    # one (length, width) for every chunk, or one per chunk
    hl = np.broadcast_to(np.maximum(np.asarray(agent_lw[0], float) - 1.0 / ppm, 0.0) / 2, yaws.shape)[:, None]
    hw = np.broadcast_to(np.maximum(np.asarray(agent_lw[1], float) - 1.0 / ppm, 0.0) / 2, yaws.shape)[:, None]
    c, s = np.cos(yaws)[:, None], np.sin(yaws)[:, None]
    f, lf = np.array([1.0, -1.0, -1.0, 1.0]) * hl, np.array([1.0, 1.0, -1.0, -1.0]) * hw
    dx, dy = f * c - lf * s, f * s + lf * c  # corners about the centre: +-forward +-left
    if rotate:  # world turned by -(yaw - pi/2) about the centre, as world_to_pixel does
        ca, sa = np.cos(-(yaws - math.pi / 2))[:, None], np.sin(-(yaws - math.pi / 2))[:, None]
        dx, dy = dx * ca - dy * sa, dx * sa + dy * ca
    pts = np.round(np.stack([(dx + extent) * ppm, (extent - dy) * ppm - 1.0], axis=-1) * SCALE)
    ok = np.isfinite(pts).all(axis=(1, 2)) & np.isfinite(np.asarray(centres, float)).all(axis=1)
    pts = np.where(ok[:, None, None], pts, 0).astype(np.int32)
    out = np.zeros((len(yaws), raw, raw), np.uint8)
    for t in np.flatnonzero(ok):
        cv2.fillPoly(out[t], [pts[t]], 255, lineType=cv2.LINE_8, shift=SHIFT)
    return out


def to_out_px(layers: np.ndarray, out_px: int) -> np.ndarray:
    """[..., raw, raw] -> [..., out_px, out_px] by nearest neighbour, which keeps the layers binary (the
    paper's sparse images); cv2's INTER_NEAREST source index floor(i * raw / out_px)."""
    raw = layers.shape[-1]
    if raw == out_px:
        return layers
    idx = _nearest(raw, out_px)
    rows = np.take(layers, idx, axis=-2)  # whole rows copied: cheap
    if layers.dtype == np.uint8 and rows.size and _cv2_columns_agree(raw, out_px):
        # the columns by cv2, every image's rows stacked into one (1.3x numpy's take of them)
        column = rows.reshape(-1, raw)
        return cv2.resize(column, (out_px, column.shape[0]),
                          interpolation=cv2.INTER_NEAREST).reshape(*layers.shape[:-2], out_px, out_px)
    return np.take(rows, idx, axis=-1)  # whatever leads them (1.3x advanced indexing)


@functools.cache
def _cv2_columns_agree(raw: int, out_px: int) -> bool:
    """Whether cv2's nearest resize takes `_nearest`'s columns for this size (it computes the scale as 1 / (out /
    raw), which may round the other way at an exact integer): checked once per size, never assumed."""
    probe = np.arange(raw, dtype=np.uint16)[None]
    return bool(np.array_equal(cv2.resize(probe, (out_px, 1), interpolation=cv2.INTER_NEAREST)[0],
                               _nearest(raw, out_px)))


def _nearest(raw: int, out_px: int) -> np.ndarray:
    return np.floor(np.arange(out_px) * (raw / out_px)).astype(np.intp)


@dataclass(frozen=True)
class Lattice:
    """The pixel lattice of a whole-map raster, on the chunks' convention: pixel (R, C) samples the
    world point ((col0 + C) / ppm, (row0 - R - 1) / ppm). col0 and row0 are integers, so a chunk
    whose centre is a multiple of 1/ppm is a plain slice of it."""

    ppm: float
    col0: int
    row0: int
    height: int
    width: int

    @classmethod
    def covering(cls, bounds: tuple[float, float, float, float], ppm: float, pad_px: int = 2) -> Lattice:
        """The smallest lattice holding (x_min, y_min, x_max, y_max), plus `pad_px` empty pixels all round."""
        x0, y0, x1, y1 = bounds
        col0, row0 = math.floor(x0 * ppm) - pad_px, math.ceil(y1 * ppm) + pad_px
        return cls(ppm, col0, row0, row0 - (math.floor(y0 * ppm) - pad_px), math.ceil(x1 * ppm) + pad_px - col0)


SUPERSAMPLE = 3  # fine pixels per raster pixel, per axis, when drawing a whole-map raster


def rasterise_tile(rings: list[list[np.ndarray]], lat: Lattice, r0: int, c0: int, size: int) -> np.ndarray:
    """[size, size] uint8 coverage of pixels r0.., c0.. of the whole-map raster of these polygons.

    Why coverage, not a binary mask: a chunk whose centre is off the lattice is a bilinear warp of
    this raster thresholded at half, and a warp of coverage keeps where each edge lies within the
    pixel (a warp of a binary mask moves edges by up to half a pixel). The polygons are drawn 3x
    finer, grown by one fine pixel and averaged: fillPoly paints the pixels a sloped edge crosses,
    so `render_chunk`'s shapes are a little fatter than the polygons, and one fine pixel of growth
    is what matches them best (measured, walkway IoU against `get_map_mask`: 0.983 grown, 0.959
    not). Axis-aligned edges on the lattice stay exact: coverage > half <=> `render_chunk`'s pixel.
    """
    s = SUPERSAMPLE
    # Fine pixel (s r + s // 2, s c + s // 2) is raster pixel (r, c): the fine lattice's origin moves by s // 2.
    fine = Lattice(lat.ppm * s, s * (lat.col0 + c0) - s // 2, s * (lat.row0 - r0) - s // 2, size * s, size * s)
    half = size * s / (2 * fine.ppm)
    canvas = np.zeros((size * s, size * s), np.uint8)
    fill_polygons(canvas, rings, (fine.col0 / fine.ppm + half, fine.row0 / fine.ppm - half), half, fine.ppm)
    canvas = cv2.dilate(canvas, np.ones((3, 3), np.uint8))  # one fine pixel: see above
    return cv2.resize(canvas, (size, size), interpolation=cv2.INTER_AREA)


def _transform(lat: Lattice, centre, extent: float, angle: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
    e = extent * lat.ppm
    co, si = math.cos(angle), math.sin(angle)
    tx = centre[0] * lat.ppm - lat.col0 - co * e - si * (e - 1)
    ty = lat.row0 - centre[1] * lat.ppm - 1 + si * e - co * (e - 1)
    return (co, si, tx), (-si, co, ty)


def crop_layers(raster: np.ndarray, lat: Lattice, centre: tuple[float, float], extent: float,
                angle: float = 0.0) -> np.ndarray:
    """[L, raw, raw] uint8 (0 / 255) chunk of a whole-map coverage raster [H, W, L], layers first.

    North-up with the chunk's pixels on the lattice: a slice, thresholded at half. Otherwise a
    bilinear warp of the few pixels under the chunk, thresholded at half. Outside the raster is
    empty (the lattice covers every polygon).

    Each layer is warped alone, straight into its plane of the chunk: cv2 warps up to 4 interleaved
    channels a call, but gathering them, joining the parts and turning them layers-first cost more than
    the calls it saves (measured on one chunk of six layers: 140 against 95 us, the same bytes).
    """
    raw = int(round(2 * extent * lat.ppm))
    n = raster.shape[2]
    (a, b, tx), (c, d, ty) = _transform(lat, centre, extent, angle)
    ix, iy = round(tx), round(ty)
    if (angle == 0.0 and abs(tx - ix) < 1e-6 and abs(ty - iy) < 1e-6
            and 0 <= ix <= lat.width - raw and 0 <= iy <= lat.height - raw):
        return _binary(np.array(_planes(raster, slice(iy, iy + raw), slice(ix, ix + raw)), order="C"))  # a copy
    out = np.zeros((n, raw, raw), np.uint8)
    # Only the pixels under the chunk are handed to cv2 (its remap indexes with 16-bit ints).
    x0 = max(math.floor(tx + min(0.0, a * raw) + min(0.0, b * raw)) - 1, 0)
    y0 = max(math.floor(ty + min(0.0, c * raw) + min(0.0, d * raw)) - 1, 0)
    x1 = min(math.ceil(tx + max(0.0, a * raw) + max(0.0, b * raw)) + 2, lat.width)
    y1 = min(math.ceil(ty + max(0.0, c * raw) + max(0.0, d * raw)) + 2, lat.height)
    live = _live_layers(raster, slice(y0, y1), slice(x0, x1)) if x0 < x1 and y0 < y1 else 0
    if not live:
        return out
    m = np.array([[a, b, tx - x0], [c, d, ty - y0]])
    planes = _planes(raster, slice(y0, y1), slice(x0, x1))
    for k in range(n):
        if live >> k & 1:  # an empty layer warps to zeros: its plane stays as it is (the same bytes, fewer warps)
            cv2.warpAffine(planes[k], m, (raw, raw), dst=out[k], flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return _binary(out)


def crop_chunk(raster: np.ndarray, lat: Lattice, centre: tuple[float, float], extent: float,
               angle: float = 0.0) -> np.ndarray:
    """`crop_layers`' chunk as [raw, raw, L] (a view of it)."""
    return np.moveaxis(crop_layers(raster, lat, centre, extent, angle), 0, 2)


def _planes(raster, rows: slice, cols: slice) -> np.ndarray:
    """[L, h, w] layers of a window of the raster: the tiles' own (a view inside one tile, whose rows cv2 reads
    strided) when it is tiled (`tiles.TiledLayers.planes`), else a layers-first copy of the array's window."""
    planes = getattr(raster, "planes", None)
    return planes(rows, cols) if planes is not None else np.ascontiguousarray(np.moveaxis(raster[rows, cols], 2, 0))


def _live_layers(raster, rows: slice, cols: slice) -> int:
    """A bit mask (bit k: layer k) with 0 only for layers with no pixel in the window: the tiles' own record when
    the raster is tiled (`tiles.TiledLayers.live`), else every layer."""
    live = getattr(raster, "live", None)
    return live(rows, cols) if live is not None else (1 << raster.shape[2]) - 1


def _binary(coverage: np.ndarray) -> np.ndarray:
    """[L, raw, raw] coverage (a C-contiguous array of ours) above half -> 255, in place, all layers in one call."""
    flat = coverage.reshape(-1, coverage.shape[-1])
    cv2.threshold(flat, 127, 255, cv2.THRESH_BINARY, dst=flat)
    return coverage


def centre_index(extent: float, ppm: float, out_px: int) -> tuple[float, float]:
    """(row, col) index-space point that chunks are symmetric about: where the agent's centre lands.

    Not the array's centre: the devkit's lattice puts the centre on pixel (raw/2 - 1, raw/2) and the
    nearest-neighbour resize shifts it again, so it is measured from the rasteriser itself (the
    centroid of a centred square), to the nearest half pixel.
    """
    sq = render_chunk([], (0.0, 0.0), 0.0, (3.0, 3.0), extent, ppm, out_px)[-1]
    r, c = np.nonzero(sq)
    return round(2 * r.mean()) / 2, round(2 * c.mean()) / 2
