"""`capstrain fit` under torchrun: torch.distributed set up from the launcher's environment.

`torchrun --nproc-per-node N $(which capstrain) fit ...` sets RANK, WORLD_SIZE, LOCAL_RANK and the
rendezvous; nothing else is needed. Without them (a plain `capstrain fit`) this is one process and
every helper here is the identity.

Conventions:
- the global batch is the config's `batch_size`, whatever the world size: each of W processes
  takes batch_size / W samples a step (it must divide), and DDP averages the gradients, so one
  step is the step one process takes on the whole batch;
- the learning rate is the config's, unchanged (no linear scaling: the global batch did not grow);
- backends: NCCL on GPUs (one per process, LOCAL_RANK's), gloo on CPUs;
- only rank 0 writes (config, metrics, health, checkpoints) and prints;
- batch statistics (z_norm "batch", ResNet-50's BatchNorm) are the global batch's on GPUs
  (SyncBatchNorm); on CPUs, where SyncBatchNorm does not run, each process's own share's.
"""

from __future__ import annotations

import datetime
import os
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist

from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.paths import env_int
from capsprep.train.engine import device as devices


@dataclass(frozen=True)
class World:
    rank: int = 0
    size: int = 1
    local_rank: int = 0
    device: str = "cpu"

    @property
    def main(self) -> bool:
        return self.rank == 0

    @property
    def on(self) -> bool:
        return self.size > 1

    @property
    def cuda(self) -> bool:
        return self.device.startswith("cuda")


def from_env(device: str = "auto") -> World:
    """The launcher's world (torchrun's variables), or one process; on `device` (`device.resolve`: "auto" is the
    GPU when there is one, under torchrun the LOCAL_RANK's)."""
    if "WORLD_SIZE" not in os.environ:
        return World(device=str(devices.resolve(device)))
    if "RANK" not in os.environ:
        raise CapsprepError("a torchrun environment without RANK: launch with torchrun")
    size, rank = env_int("WORLD_SIZE", 1, lo=1), env_int("RANK", 0)
    local = env_int("LOCAL_RANK", rank)
    if not (0 <= rank < size and 0 <= local <= rank):
        raise CapsprepError(f"a torchrun environment with RANK {rank}, WORLD_SIZE {size}, LOCAL_RANK {local}: "
                            f"launch with torchrun")
    return World(rank, size, local, str(devices.resolve(device, local_rank=local)))


def setup(device: str = "auto") -> World:
    """Join the process group the launcher describes (NCCL on GPUs, gloo on CPUs)."""
    w = from_env(device)
    devices.prepare(w.device)
    if w.on and not dist.is_initialized():
        if w.cuda:
            torch.cuda.set_device(w.local_rank)
        try:
            dist.init_process_group("nccl" if w.cuda else "gloo", timeout=datetime.timedelta(minutes=30))
        except (RuntimeError, ValueError) as e:
            raise CapsprepError(f"rank {w.rank} of {w.size} could not join the process group: "
                                f"{str(e).splitlines()[0]}") from None
    return w


def teardown() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()


def local_batch(batch_size: int, w: World) -> int:
    """Each process's share of the global batch."""
    if batch_size % w.size:
        raise CapsprepError(f"batch size {batch_size} does not split over {w.size} processes: pass --batch-size "
                            f"a multiple of {w.size} (the global batch is the config's whatever the world size)")
    return batch_size // w.size


def gather(w: World, *arrays: np.ndarray) -> list[np.ndarray]:
    """Every rank's arrays, concatenated in rank order, on every rank (validation is small: a few MB)."""
    if not w.on:
        return list(arrays)
    parts: list = [None] * w.size
    dist.all_gather_object(parts, [np.asarray(a) for a in arrays])
    return [np.concatenate([p[i] for p in parts]) for i in range(len(arrays))]


class LossOf(torch.nn.Module):
    """The training loss as a module's forward, so that DDP sees it (its hooks run in forward)."""

    def __init__(self, model: torch.nn.Module, loss):
        super().__init__()
        self.model, self.loss = model, loss

    def forward(self, layers, states, target):
        return self.loss(self.model, layers, states, target)


def wrap(model: torch.nn.Module, loss, w: World) -> torch.nn.Module:
    """A module whose forward is the loss: DDP when distributed. Every rank is dealt the same number of
    batches (`stream.deal`), so every all-reduce has all ranks at it: no uneven-inputs join is needed."""
    mod = LossOf(model, loss)
    if not w.on:
        return mod
    from torch.nn.parallel import DistributedDataParallel as DDP

    if w.cuda:  # batch statistics (z_norm "batch", ResNet-50) over the global batch
        mod = torch.nn.SyncBatchNorm.convert_sync_batchnorm(mod)
    return DDP(mod, device_ids=[w.local_rank] if w.cuda else None)
