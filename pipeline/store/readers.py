"""Readers of the stores the stages write: what the trainer, the tools and the later stages open.

Each checks what it opens (schema version, completeness, that an index or a derived store belongs to
the store it describes) and says, in one line, the command that rewrites what is wrong.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pandas as pd
import zarr

import schemas
from pipeline.errors import CapsprepError
from pipeline.store import layout, parquet, shards

BASELINE_MODELS = ("const_vel_heading", "physics_oracle")


def read_rows(grp: zarr.Group, name: str, lo: int, hi: int) -> np.ndarray:
    """Rows lo:hi of one array of a render or raster store (checksummed: damage raises, naming the shard and
    the command that rewrites it)."""
    stage = "raster" if "render_store_id" in grp.attrs else "render"
    split = grp.attrs.get("split", "SPLIT")
    return shards.read_rows(grp, name, lo, hi, f"capsprep {stage} --split {split} --overwrite")


def _open_complete(final: Path, schema: str, split: str, redo: str) -> zarr.Group:
    """A finished store of the schema's version, or one line saying what to run."""
    stage = "render" if schema == "render_store" else "raster"
    if not final.exists():
        raise CapsprepError(f"{final} is missing: run `capsprep {stage} --split {split}` first")
    grp = zarr.open_group(final, mode="r")
    want = schemas.load_doc(schema)["version"]
    if grp.attrs.get("schema_version") != want or not grp.attrs.get("complete"):
        raise CapsprepError(f"{final} has schema v{grp.attrs.get('schema_version')} (want v{want}) or is "
                            f"incomplete: {redo}")
    return grp


def open_store(out, split: str) -> tuple[zarr.Group, pd.DataFrame]:
    """The render store of a split and its index, with schema / completeness / pairing checks."""
    final, index = layout.store(out, "render", split), layout.store_index(out, "render", split)
    grp = _open_complete(final, "render_store", split, f"rerun `capsprep render --split {split} --overwrite`")
    table, meta = parquet.read_table(index, "render_index", f"capsprep render --split {split}")
    if meta.get("store_id") != grp.attrs.get("store_id"):
        raise CapsprepError(f"{index} does not belong to {final} (a run stopped while swapping them in): rerun "
                            f"`capsprep render --split {split}`, which pairs them again")
    return grp, table.to_pandas()


def open_raster(out, split: str) -> tuple[zarr.Group, pd.DataFrame, zarr.Group]:
    """(raster store, index, render store), checked complete and row for row the render store's."""
    final, idx_path = layout.store(out, "raster", split), layout.store_index(out, "raster", split)
    redo = f"rerun `capsprep input-representation --split {split} --overwrite`"
    grp = _open_complete(final, "raster_store", split, redo)
    rgrp, index = open_store(out, split)
    if grp.attrs.get("render_store_id") != rgrp.attrs.get("store_id") or int(grp.attrs["n"]) != len(index):
        raise CapsprepError(f"{final} was made from another render of {split} ({grp.attrs['n']} rows, the render "
                            f"store {len(index)}): its rows do not match: {redo}")
    table, meta = parquet.read_table(idx_path, "render_index", f"capsprep input-representation --split {split}")
    if meta.get("store_id") != grp.attrs.get("store_id"):
        raise CapsprepError(f"{idx_path} does not belong to {final} (a run stopped while swapping them in): rerun "
                            f"`capsprep input-representation --split {split}`, which pairs them again")
    return grp, table.to_pandas(), rgrp


def read_baselines(out, split: str, store_id: str) -> dict[str, np.ndarray]:
    """Baseline predictions [N, F, 2] by model, checked to belong to the given store."""
    path = layout.table(out, "baselines", split)
    table, meta = parquet.read_table(path, "baselines", f"capsprep baselines --split {split}")
    if meta.get("store_id") != store_id:
        raise CapsprepError(f"{path} was made for another render of {split}: rerun "
                            f"`capsprep baselines --split {split} --overwrite`")
    return {m: parquet.column_array(table, m) for m in BASELINE_MODELS}


def load_set(path, steps: int = 12) -> np.ndarray:
    """A trajectory set [K, steps, 2] from a pickle of lists (ours or a published one), checked."""
    path = Path(path)
    if not path.is_file():
        raise CapsprepError(f"trajectory set {path} is missing: run `capsprep trajectory-sets` "
                            "(or pass a published epsilon_*.pkl)")
    try:
        arr = np.asarray(pickle.loads(path.read_bytes()), np.float64)
    except Exception as e:
        raise CapsprepError(f"trajectory set {path} is not a pickled list of [{steps}, 2] trajectories: "
                            f"{type(e).__name__}: {str(e)[:80]}") from None
    if arr.ndim != 3 or arr.shape[1:] != (steps, 2) or len(arr) == 0:
        raise CapsprepError(f"trajectory set {path} has shape {list(arr.shape)}; expected [K, {steps}, 2]")
    if not np.isfinite(arr).all():
        raise CapsprepError(f"trajectory set {path} has non-finite values")
    return arr
