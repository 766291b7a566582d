"""Pure rasterising: polygons + pose in, uint8 layers out (the paper's sparse semantic layers).

Pixel convention, chosen to agree with the devkit's `get_map_mask`: pixel (r, c) of a raw chunk
samples the world point (x_min + c / ppm, y_max - r / ppm) ... mirrored from the devkit, whose row
index grows with +y: our row 0 is the north edge (max y), column 0 the west edge (min x).
Vertices keep sub-pixel precision (cv2.fillPoly with `shift`), where the devkit rounds them.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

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


def box_corners(centre: tuple[float, float], length: float, width: float, yaw: float) -> np.ndarray:
    """Corners of an oriented box (world coords), length along the heading."""
    c, s = math.cos(yaw), math.sin(yaw)
    fwd, left = np.array([c, s]) * length / 2, np.array([-s, c]) * width / 2
    p = np.asarray(centre, dtype=float)
    return np.stack([p + fwd + left, p - fwd + left, p - fwd - left, p + fwd - left])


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
    # fillPoly paints boundary pixels (as the devkit's masks do), which grows a shape by half a
    # pixel all round; the agent's box is inset by that much so that its area is length x width.
    inset = 1.0 / ppm
    corners = box_corners(centre, max(agent_lw[0] - inset, 0.0), max(agent_lw[1] - inset, 0.0), agent_yaw)
    fill_polygons(out[-1], [[corners]], centre, extent, ppm, angle)
    if raw == out_px:
        return out
    # Nearest neighbour keeps the layers binary (the paper's sparse images).
    return np.stack([cv2.resize(m, (out_px, out_px), interpolation=cv2.INTER_NEAREST) for m in out])


def centre_index(extent: float, ppm: float, out_px: int) -> tuple[float, float]:
    """(row, col) index-space point that chunks are symmetric about: where the agent's centre lands.

    Not the array's centre: the devkit's lattice puts the centre on pixel (raw/2 - 1, raw/2) and the
    nearest-neighbour resize shifts it again, so it is measured from the rasteriser itself (the
    centroid of a centred square), to the nearest half pixel.
    """
    sq = render_chunk([], (0.0, 0.0), 0.0, (3.0, 3.0), extent, ppm, out_px)[-1]
    r, c = np.nonzero(sq)
    return round(2 * r.mean()) / 2, round(2 * c.mean()) / 2
