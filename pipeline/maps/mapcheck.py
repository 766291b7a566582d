"""The broken-map filter: rules that say a sample's map chunks were not rendered properly.

Pure: rendered layers + poses in, one reason code out ("" when the map is fine). The first rule
that fires wins, in the order of MAP_ISSUES. Judged for a shard's samples at once (`map_issues`): per sample,
numpy's per-call cost was most of the check.
"""

from __future__ import annotations

import numpy as np

from capsprep.pipeline.layers import DRIVABLE

MAP_ISSUES = ("", "nonfinite_pose", "off_map_extent", "no_drivable_area", "agent_off_drivable")


def map_issues(layers: np.ndarray, names, xy: np.ndarray, yaw: np.ndarray, inside_extent: np.ndarray,
               history_len: np.ndarray, min_drivable_frac: float = 0.0) -> np.ndarray:
    """[N] int8 reason codes (indices into MAP_ISSUES) of N samples.

    :param layers: [N, T, L, H, W] uint8 chunks of the observed steps (oldest first); `names` their L layers, which
        hold drivable_area (the render draws it for this check when the store does not keep it).
    :param xy: [N, T, 2] agent positions; :param yaw: [N, T]; :param inside_extent: [N, T] bool.
    :param history_len: [N] real observed steps, at least 1 (only those are judged; padded rows repeat them).
    """
    n, t_n, _, h, w = layers.shape
    real = np.arange(t_n)[None, :] >= t_n - np.asarray(history_len).reshape(n, 1)  # [N, T]
    drivable = layers[:, :, list(names).index(DRIVABLE)]  # [N, T, H, W]
    frac = np.count_nonzero(drivable.reshape(n, t_n, -1), axis=2) / (h * w)
    rules = (~(np.isfinite(xy).all(axis=(1, 2)) & np.isfinite(yaw).all(axis=1)),
             (real & ~np.asarray(inside_extent, bool)).any(axis=1),
             (real & (frac <= min_drivable_frac)).any(axis=1),
             # a vehicle whose centre is off every drivable polygon
             ~drivable[:, -1, h // 2 - 1:h // 2 + 1, w // 2 - 1:w // 2 + 1].any(axis=(1, 2)))
    codes = np.zeros(n, np.int8)
    for code in range(len(rules), 0, -1):  # the first rule that fires wins: written last
        codes[rules[code - 1]] = code
    return codes


def map_issue(layers: np.ndarray, names, xy: np.ndarray, yaw: np.ndarray, inside_extent: np.ndarray,
              history_len: int, min_drivable_frac: float = 0.0) -> str:
    """Reason code for one sample: `map_issues` of it alone ([T, L, H, W] layers, [T, 2] xy, [T] yaw and
    inside_extent)."""
    code = map_issues(layers[None], names, np.asarray(xy)[None], np.asarray(yaw)[None],
                      np.asarray(inside_extent)[None], np.array([history_len]), min_drivable_frac)[0]
    return MAP_ISSUES[code]
