"""`make bench`'s GPU section: `fit`'s training samples/s for Capsule_1 and Capsule_rho at fp32 and bf16, beside
what the loader delivers to the GPU and what the GPU computes when its data is free. Each row says which of
the two bounds the run: the loader (the GPU waits) or the GPU.

Skipped, saying so, where no GPU is usable. `python -m bench.gpu --device cpu --samples 64` runs the same rows on
the CPU (to check the bench itself; its numbers are no GPU's).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
import time
from pathlib import Path

import torch

from capsprep.pipeline.config import DEFAULT_OUT
from capsprep.pipeline.errors import CapsprepError
from capsprep.train.config import PROFILES
from capsprep.train.data.stream import ShardStream, load_split, loader
from capsprep.train.engine import device as devices
from capsprep.train.engine.distributed import World
from capsprep.train.engine.epoch import train_one_epoch
from capsprep.train.engine.inference import raw_states_of
from capsprep.train.models.registry import get_model

from .record import emit

MODELS = (("Capsule_1", "last"), ("Capsule_rho", "all"))


def _sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def loader_rate(stream: ShardStream, batch: int, workers: int, dev: torch.device) -> float:
    """Samples/s the loader delivers onto the device (pinned, non-blocking copies), with no compute."""
    t0, n = time.perf_counter(), 0
    for _, layers, states, target in loader(stream, batch, workers, pin_memory=dev.type == "cuda"):
        layers.to(dev, non_blocking=True), states.to(dev, non_blocking=True), target.to(dev, non_blocking=True)
        n += len(layers)
    _sync(dev)
    return n / (time.perf_counter() - t0)


def compute_rate(model, batch: tuple, dev: torch.device, precision: str, steps: int = 10) -> float:
    """Samples/s of training steps on one batch already on the device: the GPU's bound when data is free."""
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    scaler = devices.grad_scaler(dev, precision)
    layers, states, target = (t.to(dev) for t in batch)
    x = layers.float() / 255.0

    def step():
        with devices.autocast(dev, precision):
            loss = model.training_loss(x, states, target, 1.0, 1.0)
        opt.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        scaler.step(opt)
        scaler.update()

    step()  # warm-up: cuDNN's autotuner, the allocator
    _sync(dev)
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    _sync(dev)
    return steps * len(x) / (time.perf_counter() - t0)


def fit_rate(out, maps_of: str, dev: torch.device, precision: str, samples: int, workers: int) -> tuple[float, tuple]:
    """(fit's training samples/s over `samples` rows of train, one batch of them): `train_one_epoch`, the
    loop `capstrain fit` runs, on the quick profile's recipe with the map of the last step or of every step."""
    cfg = PROFILES["quick"]
    cfg = dataclasses.replace(cfg, workers=workers, model=dataclasses.replace(cfg.model, maps_of=maps_of))
    data = load_split(out, "train")
    rows = data.rows[:samples]
    stream = ShardStream(data, cfg.seed, cfg.buffer, rows=rows)
    torch.manual_seed(0)
    model = get_model(dataclasses.replace(cfg.model, layer_names=tuple(data.attrs["layer_names"])))
    model.prepare()
    model.set_standardisation(stream.mean, stream.std, centre=stream.centre, raw_states=raw_states_of(data, rows))
    model.to(dev)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    world = World(device=str(dev))
    with tempfile.TemporaryDirectory() as tmp:
        rec = train_one_epoch(model, opt, stream, cfg, 0, Path(tmp), progress=False, world=world,
                              precision=precision)
    _, layers, states, target = next(iter(loader(stream, cfg.batch_size)))
    return rec["train_samples_per_s"], (model, (layers, states, target))


def run(out, device: str = "auto", samples: int = 4096, steps: int = 10, precisions=("32", "bf16")) -> list[dict]:
    try:
        dev = devices.resolve(device)
    except CapsprepError as e:  # the bench says why and goes on
        emit(f"gpu           skipped: {e}")
        return []
    if dev.type != "cuda" and device == "auto":
        emit("gpu           skipped: no GPU is usable here (torch.cuda.is_available() is False)")
        return []
    devices.prepare(dev)
    workers = devices.default_workers(dev)
    data = load_split(out, "train")
    stream = ShardStream(data, 0, 512, rows=data.rows[:samples])
    feed = loader_rate(stream, PROFILES["quick"].batch_size, workers, dev)
    emit(f"gpu           {devices.describe(dev)}: loader onto the device {feed:7.0f} samples/s ({workers} workers"
          f"{', pinned' if dev.type == 'cuda' else ''}) on {min(samples, len(data.rows))} samples of train")
    rows = []
    for name, maps_of in MODELS:
        for precision in precisions:
            fit_sps, (model, batch) = fit_rate(out, maps_of, dev, precision, samples, workers)
            gpu_sps = compute_rate(model, batch, dev, precision, steps)
            bound = "the GPU waits on the loader" if feed < gpu_sps else "the GPU bounds it"
            rows.append({"model": name, "precision": precision, "fit": fit_sps, "compute": gpu_sps, "loader": feed})
            emit(f"gpu           {name:<12} {precision:>4}: fit {fit_sps:7.0f} samples/s | compute alone "
                  f"{gpu_sps:7.0f}/s | loader {feed:7.0f}/s | fit/compute {fit_sps / gpu_sps:4.0%}: {bound}")
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=os.environ.get("CAPSPREP_OUT", DEFAULT_OUT))
    p.add_argument("--device", default="auto")
    p.add_argument("--samples", type=int, default=4096)
    a = p.parse_args()
    run(a.out, a.device, a.samples)


if __name__ == "__main__":
    main()
