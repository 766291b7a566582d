"""Where a command runs its model, and at what precision: the GPU when there is one (torchvision's references'
rule), the CPU otherwise, or what `--device` / `--precision` say.

- `resolve` turns "auto" / "cpu" / "cuda" / "cuda:N" into a torch.device, or one line saying why it cannot be
  used (no GPU, no such GPU). Under torchrun every process takes its LOCAL_RANK's GPU.
- `autocast` and `grad_scaler` are the mixed-precision pair of a training step: bf16 autocasts with no scaler,
  fp16 autocasts with a GradScaler (a GPU's alone), 32 is neither.
- `loader_kwargs`: what a DataLoader feeding that device should do (pinned batches on a GPU, workers by
  default there: the CPU's cores are then free to read and decode while the GPU computes).
"""

from __future__ import annotations

import contextlib
import os

import torch

from capsprep.pipeline.errors import CapsprepError
from capsprep.train.config import PRECISIONS

GPU_WORKERS = 4  # DataLoader workers by default on a GPU (never more than the machine has cores to spare)


def resolve(device: str = "auto", local_rank: int | None = None) -> torch.device:
    """The device a command runs on: `device` as given, "auto" the GPU when there is one. Under torchrun
    (`local_rank` given) "auto" and "cuda" mean this process's LOCAL_RANK's GPU; "cuda:N" is refused there."""
    choice = str(device).strip().lower()
    if choice == "auto":
        choice = "cuda" if torch.cuda.is_available() else "cpu"
    if choice == "cpu":
        return torch.device("cpu")
    if choice != "cuda" and not choice.startswith("cuda:"):
        raise CapsprepError(f"--device {device!r}: expected auto, cpu, cuda or cuda:N")
    if not torch.cuda.is_available():
        raise CapsprepError(f"--device {device}: no CUDA GPU is usable here (torch.cuda.is_available() is False): "
                            f"pass --device cpu, or leave --device auto")
    index = 0
    if choice.startswith("cuda:"):
        if local_rank is not None:
            raise CapsprepError(f"--device {device}: under torchrun each process takes its LOCAL_RANK's GPU: pass "
                                f"--device cuda or auto (CUDA_VISIBLE_DEVICES chooses the GPUs)")
        try:
            index = int(choice[5:])
        except ValueError:
            raise CapsprepError(f"--device {device!r}: expected cuda:N with N a GPU's index") from None
    elif local_rank is not None:
        index = local_rank
    count = torch.cuda.device_count()
    if not 0 <= index < count:
        raise CapsprepError(f"--device {device}: GPU {index} does not exist here ({count} visible: cuda:0 to "
                            f"cuda:{count - 1})")
    return torch.device("cuda", index)


def describe(device: torch.device) -> str:
    """"cuda:0 (NVIDIA H100 80GB HBM3)" or "cpu (2 threads)": what the first line of a run says."""
    device = torch.device(device)
    if device.type == "cuda":
        try:
            name = torch.cuda.get_device_name(device)
        except (RuntimeError, AssertionError):  # a GPU reported but not queryable (a test's, say)
            name = "CUDA GPU"
        return f"{device} ({name})"
    return f"{device} ({torch.get_num_threads()} threads)"


def check_precision(precision: str, device: torch.device) -> str:
    if precision not in PRECISIONS:
        raise CapsprepError(f"--precision {precision!r}: expected one of {', '.join(PRECISIONS)}")
    if precision == "fp16" and torch.device(device).type != "cuda":
        raise CapsprepError("--precision fp16 needs a GPU (its gradient scaler is CUDA's): on the CPU use bf16 or 32")
    return precision


def autocast(device: torch.device, precision: str):
    """The autocast context of a forward pass at `precision` (32: none)."""
    if precision == "32":
        return contextlib.nullcontext()
    dtype = torch.bfloat16 if precision == "bf16" else torch.float16
    return torch.autocast(torch.device(device).type, dtype=dtype)


def grad_scaler(device: torch.device, precision: str) -> torch.amp.GradScaler:
    """fp16's loss scaler (disabled, a pass-through, at 32 and bf16)."""
    return torch.amp.GradScaler(torch.device(device).type, enabled=precision == "fp16")


def default_workers(device: torch.device) -> int:
    """DataLoader workers when none are asked for: none on the CPU (they would take the cores the model
    computes on), a few on a GPU, leaving a core to the process that feeds it."""
    if torch.device(device).type != "cuda":
        return 0
    return max(0, min(GPU_WORKERS, (os.cpu_count() or 1) - 1))


def prepare(device: torch.device) -> None:
    """Process-wide settings for the device: cuDNN's autotuner on a GPU (the inputs' shapes are fixed)."""
    if torch.device(device).type == "cuda":
        torch.backends.cudnn.benchmark = True
