"""The broken-map filter: rules that say a sample's map chunks were not rendered properly.

Pure: rendered layers + poses in, one reason code out ("" when the map is fine). The first rule
that fires wins, in the order of MAP_ISSUES.
"""

from __future__ import annotations

import numpy as np

from capsprep.pipeline.layers import DRIVABLE

MAP_ISSUES = ("", "nonfinite_pose", "off_map_extent", "no_drivable_area", "agent_off_drivable")


def map_issue(layers: np.ndarray, names, xy: np.ndarray, yaw: np.ndarray, inside_extent: np.ndarray,
              history_len: int, min_drivable_frac: float = 0.0) -> str:
    """Reason code for one sample.

    :param layers: [T, L, H, W] uint8 chunks of the observed steps (oldest first); `names` their L layers, which
        hold drivable_area (the render draws it for this check when the store does not keep it).
    :param xy: [T, 2] agent positions; :param yaw: [T]; :param inside_extent: [T] bool.
    :param history_len: real observed steps (only those are judged; padded rows repeat them).
    """
    real = slice(layers.shape[0] - int(history_len), None)
    if not (np.isfinite(xy).all() and np.isfinite(yaw).all()):
        return "nonfinite_pose"
    if not inside_extent[real].all():
        return "off_map_extent"
    drivable = layers[real, list(names).index(DRIVABLE)] > 0
    frac = drivable.reshape(drivable.shape[0], -1).mean(axis=1)
    if np.any(frac <= min_drivable_frac):
        return "no_drivable_area"
    h, w = drivable.shape[1:]
    if not drivable[-1, h // 2 - 1:h // 2 + 1, w // 2 - 1:w // 2 + 1].any():
        return "agent_off_drivable"  # a vehicle whose centre is off every drivable polygon
    return ""
