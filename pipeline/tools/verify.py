"""`capsprep verify`: check one split's outputs end to end, reading every byte once.

Each check returns its problems as lines; nothing is repaired. A problem names the file (and the
shard and rows for the store) and the command that rewrites it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from capsprep import schemas
from capsprep.pipeline.config import StatesConfig
from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.store import advice, layout, location, parquet, readers
from capsprep.pipeline.store.readers import open_store, read_baselines, read_rows

ABSURD_Z = 1e3  # a standardised state this far out is no outlier: the statistics do not fit the split
ARRAYS = tuple(a["name"] for a in schemas.load_doc("render_store")["arrays"])


def _table(path: Path, schema: str, hint) -> tuple[object, list[str]]:
    try:
        table, meta = parquet.read_table(path, schema, hint)
    except CapsprepError as e:
        return None, [str(e)]
    return (table, meta), []


def check_parquet(out, split: str) -> tuple[dict, list[str]]:
    """tracks / states: schema, page checksums, finite values."""
    found, problems = {}, []
    for stage, path in (("tracks", layout.table(out, "tracks", split)), ("states", layout.table(out, "states", split))):
        got, errs = _table(path, stage, advice.later(stage, split=split, out=out))
        problems += errs
        if got is None:
            continue
        table, meta = got
        found[stage] = table
        if stage == "states":
            for col in ("states", "target_xy"):
                vals = parquet.column_array(table, col)
                if not np.isfinite(vals).all():
                    problems.append(f"{path}: column {col} has non-finite values: rerun "
                                    f"`{advice.capsprep('states', split=split, out=out, overwrite=True)}`")
    return found, problems


def _names(root) -> list[str]:
    """What lies in a store's folder, or in its published snapshot (a checker lists; readers never do)."""
    if not location.is_remote(root):
        return [p.name for p in Path(root).iterdir()]
    from capsprep.pipeline.store import repository

    return list(repository.open_pinned(str(root)).keys()) + ["zarr.json"]


def check_store(out, grp, index, split: str, root) -> list[str]:
    """Every shard of every array decodes with its checksums; the index describes the store (its folder or
    its published version's prefix `root`), which holds nothing but its arrays. `grp` and `index` come from
    open_store, which checked them against the schema (dtypes, shapes, the index's length)."""
    problems = []
    n, s = int(grp.attrs["n"]), int(grp.attrs["shard_samples"])
    arrays = {}
    for name in ARRAYS:  # dtypes, shapes and the index length were checked by open_store (schemas/)
        parts = []
        for lo in range(0, n, s):
            try:
                rows = read_rows(grp, name, lo, min(n, lo + s))
            except CapsprepError as e:
                problems.append(str(e))
                parts = None
                break
            if name != "layers":  # the layers are only decoded (checksums): kept, they would be the whole split
                parts.append(rows)
        if parts is not None and name != "layers":
            arrays[name] = np.concatenate(parts)
    redo = f"rerun `{advice.capsprep('render', split=split, out=out, overwrite=True)}`"
    stray = sorted(name for name in _names(root) if name not in ("zarr.json", *ARRAYS))
    if stray:
        problems.append(f"{root} holds files that are not the store's: {', '.join(stray)} (a dead worker's "
                        f"temporaries): delete them, or {redo}")
    if not np.array_equal(index.row.to_numpy(), np.arange(n)) or \
            not np.array_equal(index.shard.to_numpy(), np.arange(n) // s):
        problems.append(f"the index rows / shards do not count 0..{n - 1}: {redo}")
    if "issue" in arrays and not np.array_equal(index.map_ok.to_numpy(), arrays["issue"] == 0):
        problems.append(f"the index's map_ok disagrees with the store's issue codes: {redo}")
    if "origin" in arrays and not np.allclose(index[["x", "y", "yaw"]].to_numpy(), arrays["origin"]):
        problems.append(f"the index's x, y, yaw disagree with the store's origin: {redo}")
    ok = index.map_ok.to_numpy()
    for name in ("states", "target"):
        if name in arrays and not np.isfinite(arrays[name][ok]).all():
            problems.append(f"array {name} has non-finite values in unflagged rows: {redo}")
    stats = grp.attrs.get("stats") or {}
    mean, std = np.asarray(stats.get("mean", [np.nan]), float), np.asarray(stats.get("std", [np.nan]), float)
    if not (np.isfinite(mean).all() and np.isfinite(std).all() and (std >= 0).all()):
        states = advice.capsprep("states", split=stats.get("computed_on", "train"), out=out, overwrite=True)
        problems.append(f"the standardisation statistics are not finite: rerun `{states}` and "
                        f"{redo.removeprefix('rerun ')}")
    elif "states" in arrays and ok.any():
        z = np.abs((arrays["states"][ok] - mean) / np.asarray(stats.get("scale", StatesConfig().scale(std))))
        if z.max() > ABSURD_Z:
            f = int(np.argmax(z.reshape(-1, z.shape[-1]).max(axis=0)))
            problems.append(f"standardised states reach {z.max():.3g} (feature {stats.get('features', ['?'] * 5)[f]}, "
                            f"std {std[f]:.3g} on {stats.get('computed_on')}): the statistics do not describe this "
                            f"split; rerun `{advice.capsprep('states', split=split, out=out, overwrite=True)}` "
                            f"with --stats-split naming a split with spread, then {redo}")
    return problems


def verify(out, split: str) -> tuple[list[str], list[str]]:
    """(summary lines, problems) for one split."""
    summary = []
    tables, problems = check_parquet(out, split)
    for stage, table in tables.items():
        summary.append(f"{stage:<10} {table.num_rows:>7} rows, schema and page checksums ok")
    try:
        grp, index = open_store(out, split)
    except CapsprepError as e:
        return summary, problems + [str(e)]
    store_problems = check_store(out, grp, index, split, readers.version_of(out, "render", split))
    problems += store_problems
    n_shards = -(-int(grp.attrs["n"]) // int(grp.attrs["shard_samples"]))
    if not store_problems:
        summary.append(f"{'render':<10} {len(index):>7} samples in {n_shards} shards, every chunk's checksum ok, "
                       f"index matches, statistics finite")
    redo = f"rerun `{advice.capsprep('render', split=split, out=out, overwrite=True)}`"
    if "states" in tables and tables["states"].num_rows != len(index):
        problems.append(f"states has {tables['states'].num_rows} rows, the render store {len(index)}: {redo}")
    elif "states" in tables and tables["states"].column("entry").to_pylist() != index.entry.tolist():
        problems.append(f"the render store's entries are not the states' entries: {redo}")
    if location.is_file(layout.table(out, "baselines", split)):
        try:
            preds = read_baselines(out, split, grp.attrs["store_id"])
            summary.append(f"{'baselines':<10} {len(next(iter(preds.values()))):>7} rows, belong to this store")
        except CapsprepError as e:
            problems.append(str(e))
    return summary, problems
