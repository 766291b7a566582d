"""Readers of the stores the stages write: what the trainer, the tools and the later stages open.

Each checks what it opens (schema version, completeness, that an index or a derived store belongs to
the store it describes) and says, in one line, the command that rewrites what is wrong.
"""

from __future__ import annotations

import io
import json
import pickle
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pandas as pd
import zarr

from capsprep import schemas
from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.store import advice, commit, layout, location, parquet, repository, shards

BASELINE_MODELS = ("const_vel_heading", "physics_oracle")


def read_rows(grp: zarr.Group, name: str, lo: int, hi: int) -> np.ndarray:
    """Rows lo:hi of one array of a render or raster store (checksummed: damage raises, naming the shard and
    the command that rewrites it)."""
    def redo():  # built only when damage is found: a batch's read asks nothing of OUT or the command line
        stage = "raster" if "render_store_id" in grp.attrs else "render"
        return advice.capsprep(stage, split=grp.attrs.get("split", "SPLIT"), out=out_of(grp), overwrite=True)

    return shards.read_rows(grp, name, lo, hi, redo)


def out_of(grp: zarr.Group):
    """The OUT folder that holds a store opened from a folder; None for one on an object store."""
    return layout.out_of(getattr(grp.store, "root", None))


def _published(final):
    """Where a published store is read: its folder, or on an object store `main`'s snapshot, pinned
    (`repository.pin`: a reader that keeps it reads that version whatever is committed after)."""
    if not location.is_remote(final):
        return final
    where = repository.published(str(final))
    if where is None:
        raise FileNotFoundError(final)
    return where


def open_at(where) -> zarr.Group:
    """A store's group, read-only, at what `version_of` gave."""
    return repository.open_pinned(str(where)) if location.is_remote(where) else zarr.open_group(where, mode="r")


def open_group(final) -> zarr.Group:
    """A published store's group, read-only."""
    return open_at(_published(final))


def version_of(out, kind: str, split: str):
    """Where the published store of a split is read from (a reader that keeps this keeps reading that version,
    whatever is published after)."""
    final = layout.store(out, kind, split)
    try:
        return _published(final)
    except FileNotFoundError:
        raise CapsprepError(f"{final} is missing: run `{advice.capsprep(kind, split=split, out=out)}` first") from None


def _exists(final) -> bool:
    if location.is_remote(final):
        return repository.published(str(final)) is not None
    return Path(final).exists()


def index_of(out, kind: str, split: str):
    """The index of a published store: beside it, or on an object store its version's (by its store_id)."""
    index = layout.store_index(out, kind, split)
    if location.is_remote(out):
        attrs = repository.published_attrs(str(layout.store(out, kind, split))) or {}
        return commit.index_object(str(index), {"store_id": attrs.get("store_id", "missing")})
    return index


def _rerun(command) -> str:
    return f"rerun `{command(overwrite=True)}`"


def _open_complete(final, schema: str, command) -> zarr.Group:
    """A finished store of the schema's version whose arrays are the schema's, or one line saying what to run
    (`command(overwrite=...)`: builds the command that writes it, called only when something is wrong)."""
    if not _exists(final):
        raise CapsprepError(f"{final} is missing: run `{command()}` first")
    try:
        grp = open_group(final)
        attrs = dict(grp.attrs)
    except Exception as e:  # zarr says a cut or missing zarr.json in many ways (JSONDecodeError, GroupNotFound...)
        why = (str(e).splitlines() or [""])[0][:80]
        raise CapsprepError(f"{final} is unreadable ({type(e).__name__}: {why}): {_rerun(command)}") from None
    want = schemas.load_doc(schema)["version"]
    if attrs.get("schema_version") != want or not attrs.get("complete"):
        raise CapsprepError(f"{final} has schema v{attrs.get('schema_version')} (want v{want}) or is "
                            f"incomplete: {_rerun(command)}")
    problems = array_problems(grp, schema)
    if problems:
        raise CapsprepError(f"{problems[0]}: {_rerun(command)}")
    return grp


def array_problems(grp: zarr.Group, schema: str) -> list[str]:
    """Each array of the schema is there with its dtype and shape: N from attrs.n, T and F from attrs.dims,
    P from attrs.out_px, L from attrs.layer_names; a size the attributes do not give (the raster's H, W) must
    agree across arrays."""
    attrs = dict(grp.attrs)
    try:
        sizes = {"N": int(attrs["n"]), **{k: int(v) for k, v in (attrs.get("dims") or {}).items()}}
        if "out_px" in attrs:
            sizes["P"] = int(attrs["out_px"])
        if "layer_names" in attrs:
            sizes["L"] = len(attrs["layer_names"])
    except (KeyError, TypeError, ValueError):
        return [f"{grp.store_path} has no row count (attrs.n) or sizes (attrs.dims)"]
    doc = schemas.load_doc(schema)
    problems = size_problems(grp.store_path, sizes, doc)
    if problems:  # checked before any array is opened, let alone read: nothing is allocated from them
        return problems
    for spec in doc["arrays"]:
        name = spec["name"]
        try:
            arr = grp[name]
        except Exception:
            problems.append(f"{grp.store_path} has no array {name!r} (schema {schema})")
            continue
        if not isinstance(arr, zarr.Array) or str(arr.dtype) != spec["dtype"]:
            problems.append(f"{grp.store_path}: array {name} is {getattr(arr, 'dtype', 'a group')}, the schema "
                            f"{schema} says {spec['dtype']}")
            continue
        want = [sizes.setdefault(d, arr.shape[i]) if isinstance(d, str) and i < arr.ndim else d
                for i, d in enumerate(spec["shape"])]
        if list(arr.shape) != want:
            problems.append(f"{grp.store_path}: array {name} has shape {list(arr.shape)}, the schema {schema} says "
                            f"{spec['shape']} = {want}")
    return problems or size_problems(grp.store_path, sizes, doc)  # sizes only the arrays give (the raster's H, W)


def size_problems(where, sizes: dict, doc: dict) -> list[str]:
    """Each size of a store (N, T, ...) as its attributes or arrays give it, within the schema's `limits`: a store
    whose metadata says 10^8 crops in 40 kB would otherwise be allocated whole by its reader."""
    limits = doc.get("limits", {})
    return [f"{where}: size {k} = {v} is outside the schema {doc['name']}'s limit 0..{limits[k]}"
            for k, v in sizes.items() if k in limits and not 0 <= v <= limits[k]]


def check_where(out, split: str) -> None:
    """A reader called from Python (not the CLI, whose --split is a choice) is told of a split name that no
    version has, and of an OUT folder that does not exist, before it suggests any command."""
    from capsprep.pipeline import splits

    splits.check_split_name(split)
    if not location.is_remote(out) and not Path(out).is_dir():
        raise CapsprepError(f"OUT {out} is not a folder: pass the --out that the stages wrote into")


class RenderStore(NamedTuple):
    """A split's render store: `group` (its arrays and attributes), `index` (one row per sample, pandas), and
    `store_id`, which every file made from this store records (baselines, a run's checkpoint). A tuple, so
    `group, index = open_store(out, split)` reads as before."""

    group: zarr.Group
    index: pd.DataFrame

    @property
    def store_id(self) -> str:
        return self.group.attrs["store_id"]


def open_store(out, split: str) -> RenderStore:
    """The render store of a split and its index, with schema / completeness / pairing checks."""
    check_where(out, split)
    final, index = layout.store(out, "render", split), index_of(out, "render", split)
    command = advice.later("render", split=split, out=out)
    grp = _open_complete(final, "render_store", command)
    table, meta = parquet.read_table(index, "render_index", command)
    if table.num_rows != int(grp.attrs["n"]):
        raise CapsprepError(f"{index} has {table.num_rows} rows, {final} {grp.attrs['n']}: {_rerun(command)}")
    if meta.get("store_id") != grp.attrs.get("store_id"):
        raise CapsprepError(f"{index} does not belong to {final} (a run stopped while swapping them in): rerun "
                            f"`{command()}`, which pairs them again")
    return RenderStore(grp, table.to_pandas())


def open_crops(final) -> zarr.Group:
    """A finished map-crops store (`capsprep crops`), checked against its schema."""
    out = layout.out_of(final)
    return _open_complete(final, "crops_store", advice.later("crops", out=out))


def open_raster(out, split: str) -> tuple[zarr.Group, pd.DataFrame, zarr.Group]:
    """(raster store, index, render store), checked complete and row for row the render store's."""
    final, idx_path = layout.store(out, "raster", split), index_of(out, "raster", split)
    command = advice.later("input-representation", split=split, out=out)
    grp = _open_complete(final, "raster_store", command)
    rgrp, index = open_store(out, split)
    if grp.attrs.get("render_store_id") != rgrp.attrs.get("store_id") or int(grp.attrs["n"]) != len(index):
        raise CapsprepError(f"{final} was made from another render of {split} ({grp.attrs['n']} rows, the render "
                            f"store {len(index)}): its rows do not match: {_rerun(command)}")
    table, meta = parquet.read_table(idx_path, "render_index", command)
    if table.num_rows != int(grp.attrs["n"]):
        raise CapsprepError(f"{idx_path} has {table.num_rows} rows, {final} {grp.attrs['n']}: {_rerun(command)}")
    if meta.get("store_id") != grp.attrs.get("store_id"):
        raise CapsprepError(f"{idx_path} does not belong to {final} (a run stopped while swapping them in): rerun "
                            f"`{command()}`, which pairs them again")
    return grp, table.to_pandas(), rgrp


def read_json(path, redo: str, kind=dict):
    """The JSON object in a file we wrote (a run's splits.json, health.json, row.json, a cached score), or one line
    naming the file and `redo` when it is not JSON of that kind (cut, edited, or a link planted there)."""
    try:
        obj = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise CapsprepError(f"{path} is not readable JSON ({type(e).__name__}): {redo}") from None
    if not isinstance(obj, kind):
        raise CapsprepError(f"{path} holds a {type(obj).__name__}, not a {kind.__name__}: {redo}")
    return obj


def version_id(where, store_id: str) -> str:
    """What names the version of a store that a reader opened at `where` (what `version_of` gave): in a folder
    the store_id that its stage wrote; on an object store the Icechunk snapshot that the reader pinned (a commit
    is a new snapshot, whatever its attributes say)."""
    return repository.unpin(str(where))[1] if location.is_remote(where) else store_id


def current_version_id(out, split: str, kind: str = "render") -> str | None:
    """The version of a split's store as it is now, named as `version_id` names it (None when it is missing or
    unreadable): what a long reader compares with the one it opened, to see that it was not written again under
    it, and what a run's checkpoint is checked against."""
    try:
        if location.is_remote(out):  # main's snapshot
            where = repository.published(str(layout.store(out, kind, split)))
            return None if where is None else repository.unpin(where)[1]
        meta = json.loads((layout.store(out, kind, split) / "zarr.json").read_text())
    except (OSError, ValueError):
        return None
    return (meta.get("attributes") or {}).get("store_id") if isinstance(meta, dict) else None


def read_baselines(out, split: str, store_id: str) -> dict[str, np.ndarray]:
    """Baseline predictions [N, F, 2] by model, checked to belong to the given store
    (`open_store(out, split).store_id`)."""
    path = layout.table(out, "baselines", split)
    check_where(out, split)
    command = advice.later("baselines", split=split, out=out)
    table, meta = parquet.read_table(path, "baselines", command)
    if meta.get("store_id") != store_id:
        raise CapsprepError(f"{path} was made for another render of {split}: {_rerun(command)}")
    return {m: parquet.column_array(table, m) for m in BASELINE_MODELS}


MAX_SET = 100_000  # trajectories in a set: the CoverNet paper's largest (epsilon 2 m) has 2,206


class _Refused(pickle.UnpicklingError):
    """A pickle asked for more than plain data."""


class _PlainData(pickle.Unpickler):
    """An unpickler that builds only what pickle's own opcodes make (lists, tuples, numbers, strings): it
    resolves no global, and without one a pickle can call nothing. The devkit's published sets are lists."""

    def find_class(self, module, name):
        raise _Refused(f"it names {module}.{name}, and a trajectory set is plain lists of numbers")

    def persistent_load(self, pid):
        raise _Refused("it refers to a persistent object")


def load_set(path, steps: int = 12) -> np.ndarray:
    """A trajectory set [K, steps, 2] from a pickle of lists (ours or a published one), checked; read with an
    unpickler that runs no code (a set from elsewhere is data, never a program)."""
    path = path if location.is_remote(path) else Path(path)
    if not location.is_file(path):
        out = layout.out_of(path)  # OUT/trajectory_sets/epsilon_*.pkl
        raise CapsprepError(f"trajectory set {path} is missing: run `{advice.capsprep('trajectory-sets', out=out)}` "
                            "(or pass a published epsilon_*.pkl)")
    try:
        obj = _PlainData(io.BytesIO(location.read_bytes(path))).load()
    except _Refused as e:
        raise CapsprepError(f"trajectory set {path} is refused (never run as code): {e}") from None
    except Exception as e:
        raise CapsprepError(f"trajectory set {path} is not a pickled list of [{steps}, 2] trajectories: "
                            f"{type(e).__name__}: {str(e)[:80]}") from None
    if not isinstance(obj, (list, tuple)) or len(obj) > MAX_SET:
        raise CapsprepError(f"trajectory set {path} is not a list of at most {MAX_SET} trajectories "
                            f"({type(obj).__name__})")
    try:
        arr = np.asarray(obj, np.float64)
    except Exception as e:
        raise CapsprepError(f"trajectory set {path} is not a pickled list of [{steps}, 2] trajectories: "
                            f"{type(e).__name__}: {str(e)[:80]}") from None
    if arr.ndim != 3 or arr.shape[1:] != (steps, 2) or len(arr) == 0:
        raise CapsprepError(f"trajectory set {path} has shape {list(arr.shape)}; expected [K, {steps}, 2]")
    if not np.isfinite(arr).all():
        raise CapsprepError(f"trajectory set {path} has non-finite values")
    return arr
