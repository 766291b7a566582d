"""The public loader: capsprep's stores as batches with named fields, for your own PyTorch model.

    from train.data.batches import batches

    for b in batches("data/processed", "train", fields=("layers", "states", "target")):
        b.layers   # uint8 [B, T, 5, 64, 64]: road_segment, drivable_area, lane, walkway, agent; T = 5 steps
        b.states   # float32 [B, T, 5]: vx, vy, ax, ay, yaw, standardised with the train split's statistics
        b.target   # float32 [B, 12, 2]: the future positions at 0.5 ... 6 s, metres from the current one
        b.rows     # int64 [B]: row in the split's store and its Parquet index (render/<split>.index.parquet)

`fields` chooses what is read: without "layers" no pixel is read (they are ~99 % of a shard's bytes).
source="raster" reads the devkit's input representation (`capsprep input-representation`) instead: `b.raster` uint8
[B, 3, H, W] and `b.states` [velocity, acceleration, heading change rate, yaw]. Every unflagged sample
comes once per epoch, shuffled by (seed, epoch) and dealt over workers shard by shard, as the trainer
reads them (`ShardStream`).
"""

from __future__ import annotations

from dataclasses import dataclass
from dataclasses import fields as dataclass_fields

import torch

from pipeline.errors import CapsprepError
from train.data.stream import ShardStream, load_split

FIELDS = ("layers", "raster", "states", "target")


@dataclass
class Batch:
    rows: torch.Tensor
    states: torch.Tensor | None = None
    target: torch.Tensor | None = None
    layers: torch.Tensor | None = None
    raster: torch.Tensor | None = None

    def to(self, device) -> Batch:
        return Batch(**{f.name: None if getattr(self, f.name) is None else getattr(self, f.name).to(device)
                        for f in dataclass_fields(self)})


class _Collate:
    """Stacks the stream's (row, pixels, states, target) items into a Batch of the chosen fields (a class,
    not a closure, so that DataLoader workers can pickle it)."""

    def __init__(self, chosen: tuple[str, ...], pixels: str):
        self.chosen, self.pixels = chosen, pixels

    def __call__(self, items) -> Batch:
        rows, pix, states, target = zip(*items)
        out = {"rows": torch.tensor(rows), "states": torch.stack(states), "target": torch.stack(target)}
        if self.pixels in self.chosen:
            out[self.pixels] = torch.stack(pix)
        return Batch(**{k: v for k, v in out.items() if k == "rows" or k in self.chosen})


def batches(out, split: str, fields=("layers", "states", "target"), batch_size: int = 32, shuffle: bool = True,
            seed: int = 0, epoch: int = 0, workers: int = 0, source: str = "render",
            include_flagged: bool = False) -> torch.utils.data.DataLoader:
    """A DataLoader of `Batch`es over one split of the stores in `out` (what `make preprocess` wrote)."""
    chosen = tuple(fields)
    unknown = sorted(set(chosen) - set(FIELDS))
    if unknown:
        raise CapsprepError(f"unknown field(s) {', '.join(unknown)}; the fields are {', '.join(FIELDS)}")
    if source not in ("render", "raster"):
        raise CapsprepError(f"source must be 'render' (our layers) or 'raster' (the devkit's images), got {source!r}")
    pixels = "layers" if source == "render" else "raster"
    other = "raster" if pixels == "layers" else "layers"
    if other in chosen:
        raise CapsprepError(f"field {other!r} is not in the {source} store; its images are {pixels!r}")
    stream = ShardStream(load_split(out, split, include_flagged, source), seed=seed, shuffle=shuffle,
                         buffer=512 if shuffle else 0, images=pixels in chosen)
    stream.set_epoch(epoch)
    return torch.utils.data.DataLoader(stream, batch_size=batch_size, num_workers=workers,
                                       collate_fn=_Collate(chosen, pixels))
