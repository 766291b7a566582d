"""[ours] Symmetry augmentation in the global frame: the 8 rotations by k * 90 degrees and mirrors.

A north-up chunk rotated by 90 degrees is the chunk of the same scene rotated by 90 degrees, and a
mirrored one is the same street in a country that drives on the other side (nuScenes has both:
Boston drives on the right, Singapore on the left). Applied together to the layers, the raw states
and the target, every element of this group (the dihedral group D4) gives a physically valid sample.
It keeps a global-frame model from memorising where each street is and which way it runs.

Image convention (the store's): row 0 is the north edge, column 0 the west edge, so
``np.rot90(img, k)`` is the world rotated counter-clockwise by k * 90 degrees about the array's
centre. Chunks are centred on the agent, which the pixel lattice puts a pixel or so off the array's
centre (`pipeline.maps.raster.centre_index`), so the rotated image is shifted back by whole pixels
(edges replicated: a road running out of the chunk keeps running).
"""

from __future__ import annotations

import math

import numpy as np

N_ELEMENTS = 8  # 4 rotations x (identity, mirror)
# The subsets a run may draw from: elements 0..3 are the pure rotations. Mirrors turn right-hand
# traffic into left-hand traffic: valid for nuScenes (Boston and Singapore), a new world for a
# dataset recorded where everyone drives on one side.
GROUPS = {"d4": N_ELEMENTS, "rotations": 4}


def _rotate_xy(xy: np.ndarray, k: int) -> np.ndarray:
    """Rotate (..., 2) vectors counter-clockwise by k * 90 degrees (exact: no trigonometry)."""
    x, y = xy[..., 0], xy[..., 1]
    for _ in range(k % 4):
        x, y = -y, x
    return np.stack([x, y], axis=-1)


def _rewrap(yaw: np.ndarray) -> np.ndarray:
    """Shift an unwrapped yaw history (oldest first) by whole turns so its current value is in [-pi, pi)."""
    last = yaw[-1]
    return yaw + (((last + math.pi) % (2 * math.pi) - math.pi) - last)


def _image_of(point: tuple[float, float], n: int, k: int, mirror: bool) -> tuple[float, float]:
    """Where index-space point (row, col) of an n x n image goes under fliplr (if mirror), then rot90 k times."""
    r, c = point
    if mirror:
        c = n - 1 - c
    for _ in range(k % 4):
        r, c = n - 1 - c, r  # np.rot90: new[i, j] = old[j, n - 1 - i]
    return r, c


def _shift(img: np.ndarray, dr: int, dc: int) -> np.ndarray:
    """Move the content of [..., P, P] images by (dr, dc) pixels, replicating the edge rows / columns."""
    n = img.shape[-1]
    rows = np.clip(np.arange(n) - dr, 0, n - 1)
    cols = np.clip(np.arange(n) - dc, 0, n - 1)
    return img[..., rows[:, None], cols[None, :]]


def apply(element: int, layers: np.ndarray, states: np.ndarray, target: np.ndarray,
          centre: tuple[float, float] | None = None):
    """Transform one sample by group element 0..7 (0 = identity; 4..7 mirror x -> -x first).

    :param layers: [T, L, P, P] images; states: raw [T, 5] = v_x, v_y, a_x, a_y, yaw; target: [F, 2].
    :param centre: index-space (row, col) the chunk is centred on; the array's centre if None.
    :return: (layers, states, target), new arrays.
    """
    if not 0 <= element < N_ELEMENTS:
        raise ValueError(f"augmentation element must be in 0..{N_ELEMENTS - 1}, got {element}")
    k, mirror = element % 4, element >= 4
    layers, states, target = layers, states.astype(np.float64), target.astype(np.float64)
    yaw = states[:, 4]
    v, a = states[:, 0:2], states[:, 2:4]
    if mirror:  # x -> -x: columns reversed, x components negated, heading theta -> pi - theta
        layers = layers[..., ::-1]
        v, a, target = v * [-1, 1], a * [-1, 1], target * [-1, 1]
        yaw = math.pi - yaw
    if k:
        layers = np.rot90(layers, k, axes=(-2, -1))
        v, a, target = _rotate_xy(v, k), _rotate_xy(a, k), _rotate_xy(target, k)
        yaw = yaw + k * math.pi / 2
    n = layers.shape[-1]
    if centre is not None and element:
        r, c = _image_of(centre, n, k, mirror)
        dr, dc = int(round(centre[0] - r)), int(round(centre[1] - c))
        if dr or dc:
            layers = _shift(layers, dr, dc)
    out_states = np.concatenate([v, a, _rewrap(yaw)[:, None]], axis=1).astype(np.float32)
    return np.ascontiguousarray(layers), out_states, target.astype(np.float32)
