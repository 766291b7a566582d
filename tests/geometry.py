"""Helpers the rasterising tests share: shapely polygons as rings, and IoU of two masks."""

from __future__ import annotations

import numpy as np


def rings(polys) -> list[list[np.ndarray]]:
    """Shapely polygons as the rasteriser's [exterior, *holes] rings (closing vertex dropped)."""
    return [[np.asarray(p.exterior.coords)[:-1]] + [np.asarray(r.coords)[:-1] for r in p.interiors] for p in polys]


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two boolean masks (1 when both are empty)."""
    u = (a | b).sum()
    return 1.0 if u == 0 else (a & b).sum() / u
