"""The public loader: capsprep's stores as batches with named fields, for your own PyTorch model.

    from capsprep.train.data.batches import batches

    for b in batches("data/processed", "train", fields=("layers", "states", "target")):
        b.layers   # uint8 [B, T, L, 64, 64]: the store's layer_names (7 by default: layers.DEFAULT); T = 5 steps
        b.states   # float32 [B, T, 5]: vx, vy, ax, ay, yaw, standardised with the train split's statistics
        b.target   # float32 [B, 12, 2]: the future positions at 0.5 ... 6 s, metres from the current one
        b.rows     # int64 [B]: row in the split's store and its Parquet index (render/<split>.index.parquet)

`fields` chooses what is read: without "layers" no pixel is read (they are ~99 % of a shard's bytes).
source="raster" reads the devkit's input representation (`capsprep input-representation`) instead: `b.raster` uint8
[B, 3, H, W] and `b.states` [velocity, acceleration, heading change rate, yaw]. Every unflagged sample
comes once per epoch, shuffled by (seed, epoch) and dealt over workers in runs of whole batches, as the trainer
reads them (`ShardStream`).

`StoreDataset` is the same stream as a PyTorch `IterableDataset`, for a loop that makes its own DataLoader
(Lightning, Accelerate): `DataLoader(ds, batch_size=32, collate_fn=StoreDataset.collate)` gives the same
`Batch`es; `ds.set_epoch(e)` reshuffles; under torch.distributed every rank yields the same number of samples
(DistributedSampler's contract). `batches()` is exactly that DataLoader.
"""

from __future__ import annotations

from dataclasses import dataclass
from dataclasses import fields as dataclass_fields

import torch

from capsprep.pipeline.errors import CapsprepError
from capsprep.train.data import transfer
from capsprep.train.data.stream import ShardStream, load_split

FIELDS = ("layers", "raster", "states", "target")


@dataclass
class Batch:
    """One batch with named fields; a field that was not asked for is None. `to(device)` moves them all."""

    rows: torch.Tensor
    states: torch.Tensor | None = None
    target: torch.Tensor | None = None
    layers: torch.Tensor | None = None
    raster: torch.Tensor | None = None

    def _map(self, fn) -> Batch:
        return Batch(**{f.name: None if getattr(self, f.name) is None else fn(getattr(self, f.name))
                        for f in dataclass_fields(self)})

    def to(self, device, non_blocking: bool = False) -> Batch:
        """Every field on `device`; `non_blocking` overlaps the copy with the GPU's work when pinned."""
        return self._map(lambda t: t.to(device, non_blocking=non_blocking))

    def pin_memory(self) -> Batch:
        """Every field in page-locked memory: what `DataLoader(pin_memory=True)` calls on a batch of this type."""
        return self._map(lambda t: t.pin_memory())


def _pixels_of(source: str, chosen: tuple[str, ...]) -> str:
    """The image field of a store ("layers" for ours, "raster" for the devkit's), after checking the choice."""
    unknown = sorted(set(chosen) - set(FIELDS))
    if unknown:
        raise CapsprepError(f"unknown field(s) {', '.join(unknown)}; the fields are {', '.join(FIELDS)}")
    if source not in ("render", "raster"):
        raise CapsprepError(f"source must be 'render' (our layers) or 'raster' (the devkit's images), got {source!r}")
    pixels = "layers" if source == "render" else "raster"
    other = "raster" if pixels == "layers" else "layers"
    if other in chosen:
        raise CapsprepError(f"field {other!r} is not in the {source} store; its images are {pixels!r}")
    return pixels


def _ranks() -> tuple[int, int]:
    """(rank, world size) of the torch.distributed group this process is in, (0, 1) outside one."""
    import torch.distributed as dist

    return (dist.get_rank(), dist.get_world_size()) if dist.is_available() and dist.is_initialized() else (0, 1)


class StoreDataset(torch.utils.data.IterableDataset):
    """One split of capsprep's stores as a PyTorch IterableDataset of samples with named fields (dicts of the
    chosen fields and "rows"), under `DistributedSampler`'s contract:

    - each epoch the split's shards are permuted by (seed, epoch) and dealt over ranks, then DataLoader workers;
      every rank yields `len(ds)` samples (the same on every rank, so a DDP loop never waits at an all-reduce that
      another rank does not join). The remainder is padded by repeating samples (at most world - 1 of them), or
      dropped with `drop_last`. In one process every unflagged sample comes exactly once an epoch;
    - ranks read parts of shards, never a whole extra pass;
    - workers are dealt whole batches of `batch_size` (pass the DataLoader's), so that `len(DataLoader)` is what
      each rank yields even with several workers;
    - `set_epoch(e)` deals epoch e's order, and reaches persistent workers; iterating again without it is the
      next epoch (a loop that never calls it, as Lightning's for an IterableDataset, still reshuffles).

    :param fields: what is read, of FIELDS; without "layers" (or "raster") no pixel is read.
    :param ranks: (rank, world size); default: torch.distributed's group when one is initialised.
    :param batch_size: the DataLoader's batch size (its workers are dealt whole batches); 1 by default.
    :param drop_last: drop the samples that do not split evenly over the ranks instead of repeating others.
    """

    def __init__(self, out, split: str, fields=("layers", "states", "target"), shuffle: bool = True,
                 seed: int = 0, source: str = "render", include_flagged: bool = False,
                 ranks: tuple[int, int] | None = None, batch_size: int = 1, drop_last: bool = False):
        self.fields = tuple(fields)
        self.pixels = _pixels_of(source, self.fields)
        if not isinstance(batch_size, int) or batch_size < 1:
            raise CapsprepError(f"batch_size must be an integer >= 1, got {batch_size!r}")
        self.stream = ShardStream(load_split(out, split, include_flagged, source), seed=seed, shuffle=shuffle,
                                  buffer=512 if shuffle else 0, images=self.pixels in self.fields,
                                  ranks=ranks or _ranks(), batch_size=batch_size, drop_last=drop_last)

    def set_epoch(self, epoch: int) -> None:
        """The epoch whose permutation the next iteration deals (call it before each epoch, as with a sampler)."""
        self.stream.set_epoch(epoch)

    def __len__(self) -> int:
        """Samples this rank yields an epoch (every rank the same)."""
        return len(self.stream)

    def __iter__(self):
        for row, pix, states, target in self.stream:
            item = {"rows": row, "states": states, "target": target, self.pixels: pix}
            yield {k: v for k, v in item.items() if k == "rows" or k in self.fields}

    @staticmethod
    def collate(items: list[dict]) -> Batch:
        """A list of samples -> one `Batch` (pass it as the DataLoader's collate_fn). In a DataLoader worker the
        fields cross to the main process by value, binary pixels bit-packed, and arrive as the same tensors
        (`transfer.for_main`): read a batch's fields in the main process, not inside a worker's collate_fn."""
        return Batch(**{k: transfer.for_main(torch.tensor([it[k] for it in items]) if k == "rows" else
                                             torch.stack([it[k] for it in items]), pixels=k in ("layers", "raster"))
                        for k in items[0]})


def batches(out, split: str, fields=("layers", "states", "target"), batch_size: int = 32, shuffle: bool = True,
            seed: int = 0, epoch: int = 0, workers: int = 0, source: str = "render",
            include_flagged: bool = False, pin_memory: bool = False) -> torch.utils.data.DataLoader:
    """A DataLoader of `Batch`es over one split of the stores in `out` (what `make preprocess` wrote): the
    `StoreDataset` of the split at `epoch`, batched (`pin_memory`: for `b.to("cuda", non_blocking=True)`)."""
    ds = StoreDataset(out, split, fields, shuffle, seed, source, include_flagged, batch_size=batch_size)
    ds.set_epoch(epoch)
    return torch.utils.data.DataLoader(ds, batch_size=batch_size, num_workers=workers,
                                       collate_fn=StoreDataset.collate, pin_memory=pin_memory)
