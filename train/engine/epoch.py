"""One training epoch: J = alpha * MAE + beta * MSE per batch (the model's own loss), Adam steps, the
non-finite guard that saves the batch's rows, and the optimiser's parameter groups."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.store.atomic import write_text
from capsprep.train.config import TrainConfig
from capsprep.train.data.stream import ShardStream, loader
from capsprep.train.engine import device as devices
from capsprep.train.engine.distributed import World, gather, local_batch, wrap


def batch_loss(model, layers: torch.Tensor, states: torch.Tensor, target: torch.Tensor,
               cfg: TrainConfig | None = None):
    """The model's training loss with the run's J weights, 1 and 1 without a run (MTP and CoverNet: the
    devkit's own losses)."""
    return model.training_loss(layers, states, target, *((1.0, 1.0) if cfg is None else (cfg.alpha, cfg.beta)))


def warmup_factor(step: int, warmup_steps: int) -> float:
    """The lr's share at optimiser step `step` (0-based) of a linear warm-up over `warmup_steps` steps: 1/N at the
    first, 1 from step N - 1 on; always 1 without a warm-up."""
    return 1.0 if warmup_steps <= 0 else min(1.0, (step + 1) / warmup_steps)


def _warm_up(opt, step: int, warmup_steps: int) -> None:
    """Set each group's lr for this step of the warm-up, from the lr the schedule started it at (`initial_lr`, which
    torch's schedulers set; an optimiser without one keeps its lr there at the first step)."""
    if step < warmup_steps:
        for g in opt.param_groups:
            g["lr"] = g.setdefault("initial_lr", g["lr"]) * warmup_factor(step, warmup_steps)


def train_one_epoch(model, opt, stream: ShardStream, cfg: TrainConfig, epoch: int, run_dir: Path,
                    progress: bool = True, world: World | None = None, step=None, precision: str = "32",
                    scaler: torch.amp.GradScaler | None = None) -> dict:
    """One pass over this process's deal of the epoch. `step`: the loss as a module from `distributed.wrap`
    (made here for one process); `precision` and `scaler`: the step's arithmetic (`device.autocast`, fp16's
    scaler). On a GPU the batches come pinned and are copied without blocking."""
    from tqdm import tqdm

    world = world or World()
    loss_of = step or wrap(model, lambda m, x, s, y: batch_loss(m, x, s, y, cfg), world)
    dev = torch.device(world.device)
    scaler = scaler or devices.grad_scaler(dev, precision)
    model.train()
    stream.set_epoch(epoch)
    total, n, t0 = torch.zeros((), dtype=torch.float64).to(dev), 0, time.perf_counter()
    by_store = np.zeros(len(getattr(stream, "streams", ())), np.int64)  # a mixture's samples per store
    workers = devices.default_workers(dev) if cfg.workers is None else cfg.workers
    batch = local_batch(cfg.batch_size, world)
    batches = loader(stream, batch, workers, pin_memory=world.cuda)
    first_step = epoch * -(-len(stream) // batch)  # this epoch's first optimiser step
    with tqdm(total=len(stream) * world.size, desc=f"epoch {epoch + 1}/{cfg.epochs}", unit="sample",
              disable=not progress or None, leave=False) as bar:
        for i, (rows, layers, states, target) in enumerate(batches):
            _warm_up(opt, first_step + i, cfg.warmup_steps)
            layers, states, target = (t.to(dev, non_blocking=True) for t in (layers, states, target))
            with devices.autocast(dev, precision):
                loss = loss_of(layers.float() / 255.0, states, target)
            if not torch.isfinite(loss):  # this rank stops; torchrun then stops the others
                bad = run_dir / (f"nonfinite_batch.rank{world.rank}.json" if world.on else "nonfinite_batch.json")
                write_text(bad, json.dumps({"epoch": epoch, "rows": rows.tolist()}))
                raise CapsprepError(f"non-finite loss at epoch {epoch + 1}: batch rows saved to {bad}")
            opt.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()
            scaler.step(opt)
            scaler.update()
            total += loss.detach().double() * len(rows)
            n += len(rows)
            if len(by_store):
                by_store += np.bincount(stream.source_of(rows.numpy()), minlength=len(by_store))
            bar.update(len(rows) * world.size)  # every rank's share is the same
            if progress:
                bar.set_postfix(loss=f"{float(total) / n:.3f}",
                                sps=f"{world.size * n / (time.perf_counter() - t0):.0f}", refresh=False)
    dt = time.perf_counter() - t0
    n_all, loss_sum, stores = gather(world, np.array([n]), np.array([float(total)]), by_store)
    rec = {"train_loss": float(loss_sum.sum() / max(n_all.sum(), 1)), "train_samples": int(n_all.sum()),
           "train_samples_per_s": float(n_all.sum() / dt)}
    if len(by_store):  # every rank's counts, summed per store
        rec["train_samples_by_store"] = dict(zip(stream.labels, stores.reshape(-1, len(by_store)).sum(0).tolist()))
    return rec


def param_groups(model, cfg: TrainConfig) -> list[dict]:
    enc = model.map_encoder()
    if enc is None or cfg.encoder_lr_scale == 1.0:
        return [{"params": list(model.parameters())}]
    ids = {id(p) for p in enc.parameters()}
    return [{"params": [p for p in model.parameters() if id(p) not in ids]},
            {"params": list(enc.parameters()), "lr": cfg.lr * cfg.encoder_lr_scale}]


def optimiser(groups: list[dict], cfg: TrainConfig) -> torch.optim.Optimizer:
    """The paper's Adam; AdamW (the same steps, plus decoupled weight decay) when `weight_decay` is set."""
    if cfg.weight_decay > 0:
        return torch.optim.AdamW(groups, lr=cfg.lr, weight_decay=cfg.weight_decay)
    return torch.optim.Adam(groups, lr=cfg.lr)
