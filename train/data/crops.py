"""A map-crops store (`capsprep crops`) read for pretraining the map encoder: every crop in memory.

Crops are small (20 kB each with the paper's five layers) and read once, so the reader takes them whole rather
than streaming shards; a store that was replaced while it was read is refused (its store_id changed).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.store import readers


@dataclass(frozen=True)
class Crops:
    path: Path
    layers: np.ndarray  # [N, L, P, P] uint8, 255 inside
    yaw: np.ndarray  # [N] the pose's heading: what the agent frame turns a crop by
    map_index: np.ndarray  # [N] into maps
    layer_names: tuple[str, ...]
    maps: tuple[str, ...]
    centre_px: tuple[float, float]
    store_id: str


def open_crops(path) -> Crops:
    """The whole store at `path` (the store, or an OUT holding crops/map_crops.zarr)."""
    from capsprep.pipeline.store import layout

    path = Path(path)
    if not path.name.endswith(".zarr"):
        path = Path(layout.crops(path))
    grp = readers.open_crops(path)
    attrs = dict(grp.attrs)
    layers, origin, which = grp["layers"][:], grp["origin"][:], grp["map"][:]
    if dict(readers.open_group(path).attrs).get("store_id") != attrs["store_id"]:
        raise CapsprepError(f"{path} was replaced while it was read: run again")
    if not np.isfinite(origin).all():
        raise CapsprepError(f"{path}: {int((~np.isfinite(origin)).any(axis=1).sum())} crops have no finite pose")
    return Crops(path, layers, origin[:, 2].astype(np.float32), which, tuple(attrs["layer_names"]),
                 tuple(attrs["maps"]), tuple(attrs["centre_px"]), attrs["store_id"])
