"""ADE / FDE at 1..6 s (2 Hz): ADE_t over the first 2t predicted points, FDE_t at point 2t."""

from __future__ import annotations

import numpy as np

HORIZONS_S = (1, 2, 3, 4, 5, 6)


def ade_fde(pred: np.ndarray, true: np.ndarray, hz: float = 2.0,
            horizons_s: tuple[int, ...] = HORIZONS_S) -> tuple[np.ndarray, np.ndarray]:
    """Mean over samples of ADE_t and FDE_t (metres) for each horizon t. pred, true: [N, tau, 2]."""
    d = np.linalg.norm(np.asarray(pred, float) - np.asarray(true, float), axis=-1)  # [N, tau]
    steps = [int(round(t * hz)) for t in horizons_s]
    if max(steps) > d.shape[1]:
        raise ValueError(f"horizon {max(horizons_s)} s needs {max(steps)} points, got {d.shape[1]}")
    ade = np.array([d[:, :k].mean(axis=1).mean() for k in steps])
    fde = np.array([d[:, k - 1].mean() for k in steps])
    return ade, fde
