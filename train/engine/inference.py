"""Inference over a stream: every row's trajectories and mode probabilities (at most the 25 most likely),
the most likely one, and the targets and raw states of rows read back from the store."""

from __future__ import annotations

import numpy as np
import torch

from capsprep.pipeline.store.readers import open_at, read_rows
from capsprep.train.data.stream import ShardStream, SplitData, loader


@torch.no_grad()
def predict(model, stream: ShardStream, batch_size: int, workers: int = 0,
            device=None) -> tuple[np.ndarray, np.ndarray]:
    """Predictions [N, tau, 2] for the stream's rows (the most likely mode), in ascending row order."""
    rows, trajs, probs = predict_modes(model, stream, batch_size, workers, device=device)
    return rows, most_likely(trajs, probs)


def most_likely(trajs: np.ndarray, probs: np.ndarray) -> np.ndarray:
    """Each row's most probable trajectory [N, tau, 2] of trajectories [N, K, tau, 2] with probabilities [N, K]."""
    return trajs[np.arange(len(trajs)), probs.argmax(1)]


@torch.no_grad()
def predict_modes(model, stream: ShardStream, batch_size: int, workers: int = 0, top: int = 25,
                  min_ade: bool = False, device=None):
    """(rows, trajectories [N, K, tau, 2], probabilities [N, K]) in ascending row order (K = 1: probability 1).

    At most the `top` most likely modes are kept, most likely first (the challenge takes 25; CoverNet has
    hundreds). `min_ade` adds a 4th item: each row's ADE of its closest mode over *all* modes. The batches go to
    `device` (default: where the model's parameters are)."""
    model.eval()
    dev = torch.device(device) if device is not None else next(model.parameters()).device
    rows, trajs, probs, best = [], [], [], []
    for r, layers, states, target in loader(stream, batch_size, workers, pin_memory=dev.type == "cuda"):
        layers, states = layers.to(dev, non_blocking=True), states.to(dev, non_blocking=True)
        t, logits = model.forward_modes(layers.float() / 255.0, states)
        t = t.cpu()
        p = torch.ones(len(r), 1) if logits is None else torch.softmax(logits.cpu(), 1)
        if min_ade:
            best.append((t - target[:, None]).norm(dim=-1).mean(-1).min(1).values.numpy())
        if p.shape[1] > top:
            p, idx = p.topk(top, dim=1)
            t = t[torch.arange(len(r))[:, None], idx]
        trajs.append(t.numpy())
        probs.append(p.numpy())
        rows.append(r.numpy())
    if not rows:  # a rank dealt no shard of a small split adds nothing, and still takes part in the gather
        k = min(model.cfg.modes, top)
        empty = (np.zeros(0, np.int64), np.zeros((0, k, model.cfg.future_steps, 2), np.float32),
                 np.zeros((0, k), np.float32))
        return (*empty, np.zeros(0, np.float32)) if min_ade else empty
    rows_a = np.concatenate(rows)
    order = np.argsort(rows_a)
    out = rows_a[order], np.concatenate(trajs)[order], np.concatenate(probs)[order]
    return (*out, np.concatenate(best)[order]) if min_ade else out


def targets_of(data: SplitData, rows: np.ndarray) -> np.ndarray:
    return _array_rows(data, "target", rows)


def raw_states_of(data: SplitData, rows: np.ndarray) -> np.ndarray:
    """Raw (unstandardised, unaugmented) states [len(rows), T, 5] of the rows."""
    return _array_rows(data, "states", rows)


def _array_rows(data: SplitData, name: str, rows: np.ndarray) -> np.ndarray:
    grp = open_at(data.path)
    return read_rows(grp, name, 0, grp[name].shape[0])[rows]
