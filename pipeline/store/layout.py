"""Where every output lives inside OUT: one module, used by the stage that writes a file and by every reader.

A store is built beside its final place (`.<split>.zarr.partial`) and swapped in whole, so a reader
never sees a half-written one.
"""

from __future__ import annotations

from pathlib import Path


def dataset_marker(out) -> Path:
    return Path(out) / "dataset.json"


def tracks(out, split: str) -> Path:
    return Path(out) / "tracks" / f"{split}.parquet"


def states(out, split: str) -> Path:
    return Path(out) / "states" / f"{split}.parquet"


def stats(out, stats_split: str = "train") -> Path:
    return Path(out) / "states" / f"stats-{stats_split}.json"


def render_store(out, split: str) -> Path:
    return Path(out) / "render" / f"{split}.zarr"


def render_index(out, split: str) -> Path:
    return Path(out) / "render" / f"{split}.index.parquet"


def render_partial(out, split: str) -> Path:
    return Path(out) / "render" / f".{split}.zarr.partial"


def raster_store(out, split: str) -> Path:
    """The devkit's input representation per render row (`capsprep raster`)."""
    return Path(out) / "raster" / f"{split}.zarr"


def raster_index(out, split: str) -> Path:
    return Path(out) / "raster" / f"{split}.index.parquet"


def raster_partial(out, split: str) -> Path:
    return Path(out) / "raster" / f".{split}.zarr.partial"


def baselines(out, split: str) -> Path:
    return Path(out) / "baselines" / f"{split}.parquet"


def trajectory_set(out, epsilon: float) -> Path:
    return Path(out) / "trajectory_sets" / f"epsilon_{epsilon:g}.pkl"


def map_cache(out) -> Path:
    return Path(out) / "map_cache"
