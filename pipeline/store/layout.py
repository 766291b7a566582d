"""Where every output lives inside OUT: one module, used by the stage that writes a file and by every reader.

A store is built beside its final place (`.<split>.zarr.partial`) and swapped in whole, so a reader
never sees a half-written one.
"""

from __future__ import annotations

from pathlib import Path

TABLES = ("tracks", "states", "baselines")  # one Parquet file per split
STORES = ("render", "raster")  # a Zarr store + its Parquet index per split (raster: the devkit input representation)


def dataset_marker(out) -> Path:
    return Path(out) / "dataset.json"


def table(out, stage: str, split: str) -> Path:
    assert stage in TABLES, stage
    return Path(out) / stage / f"{split}.parquet"


def stats(out, stats_split: str = "train") -> Path:
    return Path(out) / "states" / f"stats-{stats_split}.json"


def store(out, kind: str, split: str) -> Path:
    assert kind in STORES, kind
    return Path(out) / kind / f"{split}.zarr"


def store_index(out, kind: str, split: str) -> Path:
    return store(out, kind, split).with_name(f"{split}.index.parquet")


def store_index_pending(out, kind: str, split: str) -> Path:
    """The finished index, written before the store is swapped in and renamed onto `store_index` after it."""
    index = store_index(out, kind, split)
    return index.with_name(f".{index.name}.partial")


def store_partial(out, kind: str, split: str) -> Path:
    return store(out, kind, split).with_name(f".{split}.zarr.partial")


def trajectory_set(out, epsilon: float) -> Path:
    return Path(out) / "trajectory_sets" / f"epsilon_{epsilon:g}.pkl"


def map_cache(out) -> Path:
    return Path(out) / "map_cache"
