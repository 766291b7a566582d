"""Angles and frames, one place for all of them (pure numpy).

The devkit's agent frame: the agent at the origin heading along +y, +x to its right.

`convert_global_coords_to_local` rotates global offsets by pi/2 - yaw; MTP and CoverNet predict,
and CoverNet's trajectory sets live, in this frame. These are the same rotations on arrays of
offsets (no quaternions), checked against the devkit's functions in the tests.
"""

from __future__ import annotations

import math

import numpy as np


def _rotate(xy: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotate [..., F, 2] counter-clockwise by `angle` [...] (one angle per leading index)."""
    angle = np.asarray(angle, np.float64)[..., None]
    c, s = np.cos(angle), np.sin(angle)
    x, y = xy[..., 0], xy[..., 1]
    return np.stack([c * x - s * y, s * x + c * y], axis=-1)


def to_agent(offsets: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Global-axes offsets from the agent [N, F, 2] -> the devkit's agent frame, for yaws [N]."""
    return _rotate(offsets, np.pi / 2 - np.asarray(yaw))


def to_global(local: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Agent-frame trajectories [N, F, 2] -> global-axes offsets from the agent (the inverse of to_agent)."""
    return _rotate(local, np.asarray(yaw) - np.pi / 2)


def yaw_from_quaternion(q: np.ndarray) -> np.ndarray:
    """Yaw of (w, x, y, z) quaternions: heading of the rotated x axis, as the devkit's quaternion_yaw."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


# Larger than any real city's map (nuScenes' largest canvas is 3.7 km): a map canvas, polygon or pose beyond
# this is damaged data, refused or skipped, never drawn (a 1e7 m canvas alone asks for terabytes).
MAX_MAP_M = 50_000.0


def valid_quaternion(q: np.ndarray) -> np.ndarray:
    """Which (w, x, y, z) quaternions [..., 4] are finite and of non-zero length (all zeros gives yaw 0: no
    rotation at all, not a heading)."""
    return np.isfinite(q).all(axis=-1) & (np.linalg.norm(np.nan_to_num(q), axis=-1) > 1e-6)


def inside_canvas(xy: np.ndarray, canvas: tuple[float, float]) -> np.ndarray:
    """Which points [..., 2] lie on a map's canvas, [0, width] x [0, height] (its canvas_edge)."""
    return (xy[..., 0] >= 0) & (xy[..., 1] >= 0) & (xy[..., 0] <= canvas[0]) & (xy[..., 1] <= canvas[1])


def quaternion_from_yaw(yaw: float) -> list[float]:
    """The (w, x, y, z) rotation about +z of a nuScenes record, rounded as the embedded tables store it."""
    return [round(math.cos(yaw / 2), 8), 0.0, 0.0, round(math.sin(yaw / 2), 8)]


def unwrap_yaw(yaw: np.ndarray) -> np.ndarray:
    """Unwrap along time (axis 1) so that the last (current) yaw lies in [-pi, pi)."""
    u = np.unwrap(yaw, axis=1)
    last = u[:, -1:]
    wrapped_last = (last + np.pi) % (2 * np.pi) - np.pi
    return u + (wrapped_last - last)
