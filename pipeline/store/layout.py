"""Where every output lives inside OUT: one module, used by the stage that writes a file and by every reader.

A store is built beside its final place (`.<split>.zarr.partial`) and swapped in whole, so a reader
never sees a half-written one. OUT may be an object store's URL (`s3://bucket/prefix`): its paths are
then URLs (strings), and a store is an Icechunk repository published by a commit instead (`commit.py`): its
index objects sit in `<split>.index/`, one per version, named by the version's store_id.
"""

from __future__ import annotations

from pathlib import Path

from capsprep.pipeline.store import location


def at(out, *parts: str):
    """OUT/parts...: a Path in a folder, a URL string on an object store."""
    return location.join(out, *parts) if location.is_remote(out) else location.local_path(out).joinpath(*parts)

TABLES = ("tracks", "states", "baselines")  # one Parquet file per split
STORES = ("render", "raster")  # a Zarr store + its Parquet index per split (raster: the devkit input representation)


def out_of(path):
    """The OUT folder that holds an output two levels inside it (OUT/<stage>/<file or store>): every output's
    place above; None on an object store, whose advice then names the OUT of the command that runs."""
    return None if path is None or location.is_remote(path) else location.local_path(path).parent.parent


def dataset_marker(out) -> Path:
    return at(out, "dataset.json")


def table(out, stage: str, split: str) -> Path:
    assert stage in TABLES, stage
    return at(out, stage, f"{split}.parquet")


def stats(out, stats_split: str = "train") -> Path:
    return at(out, "states", f"stats-{stats_split}.json")


def store(out, kind: str, split: str) -> Path:
    assert kind in STORES, kind
    return at(out, kind, f"{split}.zarr")


def store_index(out, kind: str, split: str) -> Path:
    """The index beside the store; on an object store, the folder of its versions' indexes."""
    if location.is_remote(out):
        return at(out, kind, f"{split}.index")
    return store(out, kind, split).with_name(f"{split}.index.parquet")


def store_index_pending(out, kind: str, split: str) -> Path:
    """The finished index, written before the store is swapped in and renamed onto `store_index` after it."""
    index = store_index(out, kind, split)
    return index.with_name(f".{index.name}.partial")


def store_partial(out, kind: str, split: str) -> Path:
    return store(out, kind, split).with_name(f".{split}.zarr.partial")


def crops(out) -> Path:
    """`capsprep crops`: map crops with no trajectory (one store per OUT; its config in its attributes)."""
    return at(out, "crops", "map_crops.zarr")


def trajectory_set(out, epsilon: float) -> Path:
    return at(out, "trajectory_sets", f"epsilon_{epsilon:g}.pkl")


def picture(out, split: str, row: int) -> Path:
    """`capsprep show`'s picture of one sample."""
    return at(out, "show", f"{split}-{row}.png")


def locks(folder) -> Path:
    """The stage locks of an OUT folder (or a run dir): one file per stage and split (`lock.py`)."""
    return location.local_path(folder) / ".locks"


def map_cache(out) -> Path:
    return at(out, "map_cache")


def local_cache(out, name: str) -> Path:
    """A cache that only this host reads (the annotation index, a worker's copy of the map cache): in OUT when
    OUT is a folder; for a bucket, under CAPSPREP_CACHE (default ~/.cache/capsprep), one folder per OUT URL."""
    if not location.is_remote(out):
        return location.local_path(out) / name
    import hashlib
    import os

    root = Path(os.environ.get("CAPSPREP_CACHE") or Path.home() / ".cache" / "capsprep")
    return root / hashlib.sha256(str(out).rstrip("/").encode()).hexdigest()[:16] / name
