"""ADE / FDE at each whole second of the future (2 Hz: 1..6 s for the challenge's 12 points): ADE_t over the
first 2t predicted points, FDE_t at point 2t."""

from __future__ import annotations

import numpy as np

HORIZONS_S = (1, 2, 3, 4, 5, 6)  # the challenge's: a 6 s future (the paper's tables)


def horizons(future_steps: int, hz: float = 2.0) -> tuple[int, ...]:
    """The whole seconds a future of `future_steps` points covers (12 at 2 Hz: 1..6 s)."""
    return tuple(range(1, int(future_steps / hz) + 1))


def ade_fde(pred: np.ndarray, true: np.ndarray, hz: float = 2.0,
            horizons_s: tuple[int, ...] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Mean over samples of ADE_t and FDE_t (metres) for each horizon t (default: every whole second of the
    future given). pred, true: [N, tau, 2]."""
    d = np.linalg.norm(np.asarray(pred, float) - np.asarray(true, float), axis=-1)  # [N, tau]
    horizons_s = horizons(d.shape[1], hz) if horizons_s is None else horizons_s
    if not horizons_s:
        raise ValueError(f"a future of {d.shape[1]} points at {hz:g} Hz has no whole second to score")
    steps = [int(round(t * hz)) for t in horizons_s]
    if max(steps) > d.shape[1]:
        raise ValueError(f"horizon {max(horizons_s)} s needs {max(steps)} points, got {d.shape[1]}")
    ade = np.array([d[:, :k].mean(axis=1).mean() for k in steps])
    fde = np.array([d[:, k - 1].mean() for k in steps])
    return ade, fde
