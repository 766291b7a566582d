"""Benchmark: the shard loader against an in-memory numpy copy, and model train / inference speed.

Targets: the loader is never the bottleneck (>= 10x training throughput) and reaches >= 50 % of
reading the same arrays from memory.
"""

from __future__ import annotations

import time

import numpy as np
import torch
import zarr

from train.data import ShardStream, collate, load_split, loader
from train.loop import loss_fn
from train.model import CapsulePredictor, ModelConfig


def _loader_rate(stream, workers: int, batch: int = 64) -> float:
    t0 = time.perf_counter()
    n = sum(len(rows) for rows, *_ in loader(stream, batch, workers))
    return n / (time.perf_counter() - t0)


def _memory_rate(data, stream, batch: int = 64) -> float:
    grp = zarr.open_group(data.path, mode="r")
    layers, states, target = grp["layers"][:], grp["states"][:], grp["target"][:]  # the in-memory copy
    rows = np.random.default_rng(0).permutation(stream.rows)
    t0 = time.perf_counter()
    for i in range(0, len(rows), batch):
        items = [(int(r), torch.from_numpy(layers[r]), torch.from_numpy(((states[r] - stream.mean) / stream.std)
                                                                          .astype(np.float32)),
                  torch.from_numpy(target[r])) for r in rows[i:i + batch]]
        collate(items)
    return len(rows) / (time.perf_counter() - t0)


def _model_rates(maps_of: str, batch: int = 32) -> tuple[float, float]:
    torch.manual_seed(0)
    model = CapsulePredictor(ModelConfig(maps_of=maps_of))
    opt = torch.optim.Adam(model.parameters(), 5e-4)
    x, s, y = torch.rand(batch, 5, 5, 64, 64), torch.randn(batch, 5, 5), torch.randn(batch, 12, 2)
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        loss = loss_fn(model(x, s), y, 1.0, 1.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    with torch.no_grad():
        model.eval()
        t0 = time.perf_counter()
        model(x, s)
        infer = batch / (time.perf_counter() - t0)
    return batch / min(times[1:]), infer


def run(out) -> None:
    data = load_split(out, "train")
    stream = ShardStream(data, seed=0, buffer=512)
    mem = _memory_rate(data, stream)
    rates = {w: _loader_rate(stream, w) for w in (0, 2)}
    print(f"loader        train {len(stream)} samples | 0 workers {rates[0]:6.0f}/s | 2 workers {rates[2]:6.0f}/s | "
          f"in-memory copy {mem:6.0f}/s | ratio {rates[0] / mem:.0%} / {rates[2] / mem:.0%} (target >= 50%)")
    for maps_of, name in (("all", "Capsule_rho"), ("last", "Capsule_1")):
        tr, inf = _model_rates(maps_of)
        print(f"model         {name:<12} train {tr:6.1f} samples/s | inference {inf:6.1f} samples/s | "
              f"loader/train {max(rates.values()) / tr:5.0f}x (target >= 10x)")
