"""`capstrain predict`: a challenge submission, one devkit `Prediction` record per sample.

Records are written as `nuscenes.eval.prediction.data_classes.Prediction.serialize` writes them:
instance and sample tokens, modes [K, 12, 2] in the global frame (the stored origin plus our
offsets) and K probabilities that sum to 1. A single-mode model writes 1 mode with probability 1.
The physics baselines get their own files, on the same samples.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from capsprep.pipeline.store.atomic import write_text
from capsprep.pipeline.store.readers import read_baselines
from capsprep.train.eval.report import run_predictions


def records(index, rows: np.ndarray, offsets: np.ndarray, probs: np.ndarray | None = None) -> list[dict]:
    """offsets [N, K, F, 2] (or [N, F, 2]) relative to each row's origin -> serialised Predictions."""
    offsets = offsets[:, None] if offsets.ndim == 3 else offsets
    probs = np.full(offsets.shape[:2], 1.0) if probs is None else np.asarray(probs, np.float64)
    probs = probs / probs.sum(axis=1, keepdims=True)  # float32 softmax sums to 1 only within ~1e-7
    sel = index.iloc[rows]
    origin = sel[["x", "y"]].to_numpy()
    glob = offsets + origin[:, None, None, :]
    return [{"instance": inst, "sample": samp, "prediction": g.tolist(), "probabilities": p.tolist()}
            for inst, samp, g, p in zip(sel.instance_token, sel.sample_token, glob, probs)]


def submission_path(run_dir: Path, split: str, model: str | None = None) -> Path:
    return Path(run_dir) / (f"predictions_{split}.json" if model is None else f"predictions_{split}_{model}.json")


def run_predict(out, run_dir, split: str | None = None, checkpoint: str = "best.pt", batch_size: int = 64,
                allow_changed_stores: bool = False, device: str = "auto") -> dict:
    split, data, cfg, rows, (trajs, probs) = run_predictions(out, run_dir, split, checkpoint, batch_size, modes=True,
                                                             allow_changed_stores=allow_changed_stores, device=device)
    written = {cfg.model.name: submission_path(run_dir, split)}
    write_text(written[cfg.model.name], json.dumps(records(data.index, rows, trajs, probs)))
    for name, p in read_baselines(out, split, data.attrs["store_id"]).items():
        written[name] = submission_path(run_dir, split, name)
        write_text(written[name], json.dumps(records(data.index, rows, p[rows])))
    return {"split": split, "n": len(rows), "paths": written}
