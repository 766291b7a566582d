"""Benchmark: the shard loader against an in-memory numpy copy, and model train / inference speed.

Targets: the loader is never the bottleneck (>= 10x training throughput) and reaches >= 50 % of
reading the same arrays from memory.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import torch

from capsprep.pipeline.store.readers import open_at
from capsprep.train.config import ModelConfig
from capsprep.train.data.stream import ShardStream, collate, load_split, loader
from capsprep.train.models.capsules import squash
from capsprep.train.models.modes import loss_fn
from capsprep.train.models.predictors import PrimaryCapsules, UnfusedPrimaryCapsules
from capsprep.train.models.registry import get_model

from .record import emit


def _loader_rate(stream, workers: int, batch: int = 64) -> float:
    t0 = time.perf_counter()
    n = sum(len(rows) for rows, *_ in loader(stream, batch, workers))
    return n / (time.perf_counter() - t0)


def _memory_rate(data, stream, batch: int = 64) -> float:
    grp = open_at(data.path)
    layers, states, target = grp["layers"][:], grp["states"][:], grp["target"][:]  # the in-memory copy
    rows = np.random.default_rng(0).permutation(stream.rows)
    t0 = time.perf_counter()
    for i in range(0, len(rows), batch):
        items = [(int(r), torch.from_numpy(layers[r]), torch.from_numpy(((states[r] - stream.mean) / stream.std)
                                                                          .astype(np.float32)),
                  torch.from_numpy(target[r])) for r in rows[i:i + batch]]
        collate(items)
    return len(rows) / (time.perf_counter() - t0)


def _read_floor(data, stream) -> tuple[float, float]:
    """What the loader cannot go below: zarr reading whole shards (layers, states, target), and the
    zstd decode alone of the same layer chunks (numcodecs, no zarr), in samples/s."""
    from numcodecs import Zstd

    grp = open_at(data.path)
    n, s = int(grp.attrs["n"]), stream.s
    t0 = time.perf_counter()
    for lo in range(0, n, s):
        grp["layers"][lo:lo + s], grp["states"][lo:lo + s], grp["target"][lo:lo + s]
    zarr_rate = n / (time.perf_counter() - t0)
    c = int(grp.attrs["chunk_samples"])
    z = Zstd(level=int(grp.attrs["config"]["codec_level"]))
    layers = grp["layers"][:]
    encoded = [z.encode(np.ascontiguousarray(layers[lo:lo + c])) for lo in range(0, n, c)]
    t0 = time.perf_counter()
    for e in encoded:
        z.decode(e)
    return zarr_rate, n / (time.perf_counter() - t0)


def _model_rates(maps_of: str, batch: int = 32, unfused: bool = False, name: str = "capsule") -> tuple[float, float]:
    torch.manual_seed(0)
    model = get_model(ModelConfig(name=name, maps_of=maps_of))
    if unfused:
        model.encoder.primary = UnfusedPrimaryCapsules()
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
    emit(f"loader        train {len(stream)} samples, shuffled epoch | 0 workers {rates[0]:6.0f}/s | 2 workers "
          f"{rates[2]:6.0f}/s | in-memory copy {mem:6.0f}/s | ratio {rates[0] / mem:.0%} / {rates[2] / mem:.0%} "
          f"(target >= 50%)")
    zarr_rate, decode = _read_floor(data, stream)
    emit(f"loader bound  zarr shard reads alone {zarr_rate:6.0f}/s | zstd decode alone {decode:6.0f}/s | loader "
          f"<= 1 / (1/memory + 1/zarr) = {1 / (1 / mem + 1 / zarr_rate):6.0f}/s "
          f"({1 / (1 / mem + 1 / zarr_rate) / mem:.0%} of memory) on one core")
    for maps_of, name, model in (("all", "Capsule_rho", "capsule"), ("last", "Capsule_1", "capsule"),
                                 ("all", "ResNet-50_rho", "resnet50"), ("last", "ResNet-50_1", "resnet50"),
                                 ("last", "States only", "states")):
        tr, inf = _model_rates(maps_of, name=model)
        line = f"model         {name:<13} train {tr:6.1f} samples/s | inference {inf:6.1f} samples/s"
        if model != "states":  # the states-only network trains faster than any loader that reads layers
            line += f" | loader/train {max(rates.values()) / tr:5.0f}x (target >= 10x)"
        if model == "capsule":
            ref = _model_rates(maps_of, unfused=True)[0]
            line += f" | 4 separate stacks {ref:6.1f}/s: fused x{tr / ref:.2f}"
        emit(line)
    for label, maps_of in (("quick profile (Capsule_1)", "last"), ("Capsule_rho, same options", "all")):
        skip, every = _dropout_rates(maps_of)
        emit(f"map dropout   {label}, dropout 0.5, train | encoder on the kept samples {skip:6.1f} samples/s | "
              f"on every sample (the code before) {every:6.1f}/s | x{skip / every:.2f}")
    cl, plain = _layout_rates()
    emit(f"conv layout   primary capsules fwd+bwd, 160 images | channels-last {cl:6.0f} images/s | contiguous "
          f"(the code before) {plain:6.0f}/s | x{cl / plain:.2f}")
    conv, peak = _conv_rate(), _matmul_rate()
    emit(f"convolutions  primary capsules fwd+bwd {conv:6.1f} GFLOP/s | fp32 matmul 2048^2 {peak:6.1f} GFLOP/s "
          f"(the machine's practical peak) | ratio {conv / peak:.0%}")


def _alternate(steps: dict, rounds: int = 4) -> dict:
    """Best time of each step, the steps run in turns (A, B, A, B, ...) so that both see the same machine."""
    best = {k: float("inf") for k in steps}
    for _ in range(rounds):
        for k, f in steps.items():
            t0 = time.perf_counter()
            f()
            best[k] = min(best[k], time.perf_counter() - t0)
    return best


def _dropout_rates(maps_of: str, batch: int = 32) -> tuple[float, float]:
    """Training samples/s of the quick profile's model with map dropout 0.5: the encoder on the kept samples only
    (today) against the encoder on every sample and the dropped codes zeroed afterwards (the code before)."""
    from capsprep.train.config import PROFILES

    torch.manual_seed(0)
    model = get_model(dataclasses.replace(PROFILES["quick"].model, maps_of=maps_of)).train()
    opt = torch.optim.Adam(model.parameters(), 1e-3)
    x, s, y = torch.rand(batch, 5, 5, 64, 64), torch.randn(batch, 5, 5), torch.randn(batch, 12, 2)
    skip = model.map_kept

    def every(b, device):  # the same draw, the encoder on every sample
        keep, _ = skip(b, device)
        return keep, torch.ones_like(keep)

    def step(kept):
        def go():
            model.map_kept = kept
            loss = loss_fn(model(x, s), y, 1.0, 1.0)
            opt.zero_grad()
            loss.backward()
            opt.step()
        return go

    step(skip)()  # warm-up
    best = _alternate({"skip": step(skip), "every": step(every)})
    return batch / best["skip"], batch / best["every"]


def _layout_rates(batch: int = 160) -> tuple[float, float]:
    """Images/s of the primary capsules' fwd + bwd with channels-last weights (today) and contiguous ones."""
    torch.manual_seed(0)
    cl = PrimaryCapsules()
    plain = PrimaryCapsules().to(memory_format=torch.contiguous_format)
    plain.load_state_dict(cl.state_dict())
    x = torch.rand(batch, 1, 64, 64)

    def plain_forward(x):  # the code before: no layout change
        return squash(plain.lower2(plain.lower1(plain.base(x))).reshape(batch, 4, -1).transpose(1, 2))

    steps = {"cl": lambda: cl(x).sum().backward(), "plain": lambda: plain_forward(x).sum().backward()}
    for f in steps.values():
        f()
    best = _alternate(steps)
    return batch / best["cl"], batch / best["plain"]


def _conv_flops(module: torch.nn.Module, x: torch.Tensor) -> float:
    """Forward multiply-adds x 2 of every Conv2d in `module` on input x (from the output shapes)."""
    total = []

    def hook(m, _, out):
        total.append(2.0 * out.numel() * (m.in_channels // m.groups) * m.kernel_size[0] * m.kernel_size[1])

    handles = [m.register_forward_hook(hook) for m in module.modules() if isinstance(m, torch.nn.Conv2d)]
    with torch.no_grad():
        module(x)
    for h in handles:
        h.remove()
    return sum(total)


def _conv_rate(batch: int = 160) -> float:
    """GFLOP/s of the primary capsules' convolutions, fwd + bwd (bwd ~ 2x fwd: input and weight grads)."""
    torch.manual_seed(0)
    prim = PrimaryCapsules()
    x = torch.rand(batch, 1, 64, 64)
    flops = 3.0 * _conv_flops(prim, x)
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        prim(x).sum().backward()
        times.append(time.perf_counter() - t0)
    return flops / min(times) / 1e9


def _matmul_rate(n: int = 2048) -> float:
    a, b = torch.rand(n, n), torch.rand(n, n)
    a @ b
    t0 = time.perf_counter()
    for _ in range(5):
        a @ b
    return 5 * 2.0 * n ** 3 / (time.perf_counter() - t0) / 1e9
