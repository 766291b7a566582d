"""How a batch crosses from a DataLoader worker to the main process: small arrays by value, binary layers
bit-packed, eight pixels a byte.

A worker's queue moves every tensor of a batch into a new shared-memory segment, whose file descriptor the main
process then fetches over a socket, and the first write of each 4 kB page of it is a page fault. For 32 samples of
5 steps x 7 layers (4.6 MB) plus rows, states and targets, that cost ~7 ms of the worker's time, as much as its
reading, decoding and stacking of the batch (8 ms), and 2 ms more in the main process; on two cores two workers
were then no faster than none (850 scenes' train, 2026-12-25). The layers are 0 or 255
(schemas/render_store.json), so a worker sends them packed (573 kB), and those bytes and the small arrays go
through the queue's pipe as plain bytes: 8.7 -> 4.2 ms of both processes' time a batch (a DataLoader of 2
workers yielding ready batches, 2026-12-25). The main process unpacks them where it unpickles the batch, so the batch it
gets holds the same tensors, bit for bit.

Only in a worker; pixels that are not binary (the devkit's RGB raster) and anything over BY_VALUE_BYTES cross as
tensors, the DataLoader's own way. At 0 workers nothing is pickled and nothing changes.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import get_worker_info

INSIDE = 255  # a layer's value inside its shape (schemas/render_store.json: "255 inside ..., 0 outside")
BY_VALUE_BYTES = 1 << 20  # bigger arrays through a pipe cost more than a segment: 4.6 MB took 18 ms a batch


def unpack(bits: np.ndarray, shape: tuple[int, ...]) -> torch.Tensor:
    """The uint8 layers (0 or INSIDE) of `shape` that `Packed` packed, as a new tensor (run where a batch is
    unpickled)."""
    n = int(np.prod(shape))
    if bits.dtype != np.uint8 or bits.ndim != 1 or bits.size != -(-n // 8):
        raise ValueError(f"{bits.size} packed bytes of {bits.dtype} do not hold layers of shape {shape}")
    out = np.unpackbits(bits, count=n).reshape(shape)
    np.multiply(out, INSIDE, out=out)
    return torch.from_numpy(out)


class Packed:
    """Binary layers packed in a worker; unpickled, the layers' tensor again (`unpack`)."""

    def __init__(self, layers: np.ndarray):
        self.shape = tuple(layers.shape)
        self.bits = np.packbits(layers, axis=None)

    def __reduce__(self):
        return unpack, (self.bits, self.shape)


class ByValue:
    """A small array pickled as its bytes (no shared-memory segment); unpickled, a tensor of it."""

    def __init__(self, a: np.ndarray):
        self.a = a

    def __reduce__(self):
        return torch.from_numpy, (self.a,)


def binary(layers: np.ndarray) -> bool:
    """Every value is 0 or INSIDE."""
    return np.count_nonzero(layers) == np.count_nonzero(layers == INSIDE)


def for_main(t: torch.Tensor, pixels: bool = False) -> torch.Tensor | Packed | ByValue:
    """`t` as a DataLoader worker should send it to the main process: binary uint8 pixels `Packed`, a small array
    `ByValue`, anything else the tensor itself; in the main process always the tensor itself."""
    if get_worker_info() is None:
        return t
    x = t.numpy()
    if pixels and x.dtype == np.uint8 and binary(x):
        return Packed(x)
    return ByValue(x) if x.nbytes <= BY_VALUE_BYTES else t
