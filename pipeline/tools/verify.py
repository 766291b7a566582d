"""`capsprep verify`: check one split's outputs end to end, reading every byte once.

Each check returns its problems as lines; nothing is repaired. A problem names the file (and the
shard and rows for the store) and the command that rewrites it.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from capsprep import schemas
from capsprep.pipeline.config import StatesConfig
from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.store import advice, layout, location, parquet, readers, shards
from capsprep.pipeline.store.readers import open_store, read_baselines, read_rows

ABSURD_Z = 1e3  # a standardised state this far out is no outlier: the statistics do not fit the split
ARRAYS = tuple(a["name"] for a in schemas.load_doc("render_store")["arrays"])


def check_parquet(out, split: str) -> tuple[dict, list[str]]:
    """tracks / states: schema, page checksums, finite values, read a row group at a time (verify holds one
    group, never the split). Returns each table's `Entries` (what the store is checked against)."""
    found, problems = {}, []
    for stage in ("tracks", "states"):
        path = layout.table(out, stage, split)
        try:
            _, parts = parquet.read_groups(path, stage, advice.later(stage, split=split, out=out), parquet.ROW_GROUP)
            entries, bad = Entries(), set()
            for part in parts:
                entries.add(part.column("entry").to_pylist())
                if stage == "states":
                    bad |= {col for col in ("states", "target_xy")
                            if not np.isfinite(parquet.column_array(part, col)).all()}
        except CapsprepError as e:
            problems.append(str(e))
            continue
        found[stage] = entries
        for col in sorted(bad):
            problems.append(f"{path}: column {col} has non-finite values: rerun "
                            f"`{advice.capsprep('states', split=split, out=out, overwrite=True)}`")
    return found, problems


class Entries:
    """A table's entries, in order, as their count and a digest: what verify compares with the index (a split's
    entries held as Python strings were 0.25 kB a row of its memory)."""

    def __init__(self, entries=()):
        self.n, self._h = 0, hashlib.sha256()
        self.add(entries)

    def add(self, entries) -> None:
        for e in entries:
            self._h.update(e.encode() + b"\0")
            self.n += 1

    def __len__(self) -> int:
        return self.n

    def __eq__(self, other) -> bool:
        return isinstance(other, Entries) and (self.n, self._h.digest()) == (other.n, other._h.digest())


def _names(root) -> list[str]:
    """What lies in a store's folder, or in its published snapshot (a checker lists; readers never do)."""
    if not location.is_remote(root):
        return [p.name for p in Path(root).iterdir()]
    from capsprep.pipeline.store import repository

    return list(repository.open_pinned(str(root)).keys()) + ["zarr.json"]


def check_store(out, grp, index, split: str, root) -> list[str]:
    """Every shard of every array decodes with its checksums; the index describes the store (its folder or
    its published version's prefix `root`), which holds nothing but its arrays. `grp` and `index` come from
    open_store, which checked them against the schema (dtypes, shapes, the index's length). Read a shard at a
    time: verify holds one shard, never the split."""
    n, s = int(grp.attrs["n"]), int(grp.attrs["shard_samples"])
    redo = f"rerun `{advice.capsprep('render', split=split, out=out, overwrite=True)}`"
    problems = []
    stray = sorted(name for name in _names(root) if name not in ("zarr.json", *ARRAYS))
    if stray:
        problems.append(f"{root} holds files that are not the store's: {', '.join(stray)} (a dead worker's "
                        f"temporaries): delete them, or {redo}")
    if not np.array_equal(index.row.to_numpy(), np.arange(n)) or \
            not np.array_equal(index.shard.to_numpy(), np.arange(n) // s):
        problems.append(f"the index rows / shards do not count 0..{n - 1}: {redo}")
    stats = grp.attrs.get("stats") or {}
    mean, std = np.asarray(stats.get("mean", [np.nan]), float), np.asarray(stats.get("std", [np.nan]), float)
    stats_ok = bool(np.isfinite(mean).all() and np.isfinite(std).all() and (std >= 0).all())
    if not stats_ok:
        states = advice.capsprep("states", split=stats.get("computed_on", "train"), out=out, overwrite=True)
        problems.append(f"the standardisation statistics are not finite: rerun `{states}` and "
                        f"{redo.removeprefix('rerun ')}")
    scale = np.asarray(stats.get("scale", StatesConfig().scale(std))) if stats_ok else None
    damaged, disagree, z_max, z_feature = set(), set(), 0.0, 0
    map_ok, origin = index.map_ok.to_numpy(), index[["x", "y", "yaw"]].to_numpy()
    per = shards.per_read(grp["layers"], s)
    for lo in range(0, n, s):
        hi = min(n, lo + s)
        rows = {}
        for name in ARRAYS:
            if name in damaged:
                continue
            try:
                if name == "layers":  # only decoded (their checksums), a read's piece at a time (shards.per_read)
                    for a in range(lo, hi, per):
                        read_rows(grp, name, a, min(hi, a + per))
                else:
                    rows[name] = read_rows(grp, name, lo, hi)
            except CapsprepError as e:
                problems.append(str(e))
                damaged.add(name)  # its first damaged shard is said; the other arrays are read on
        ok = map_ok[lo:hi]
        if "issue" in rows and not np.array_equal(ok, rows["issue"] == 0):
            disagree.add("map_ok")
        if "origin" in rows and not np.allclose(origin[lo:hi], rows["origin"]):
            disagree.add("origin")
        disagree |= {name for name in ("states", "target") if name in rows and not np.isfinite(rows[name][ok]).all()}
        if scale is not None and "states" in rows and ok.any():
            z = np.abs((rows["states"][ok] - mean) / scale).reshape(-1, len(mean))
            if z.max() > z_max:
                z_max, z_feature = float(z.max()), int(np.argmax(z.max(axis=0)))
    if "map_ok" in disagree:
        problems.append(f"the index's map_ok disagrees with the store's issue codes: {redo}")
    if "origin" in disagree:
        problems.append(f"the index's x, y, yaw disagree with the store's origin: {redo}")
    problems += [f"array {name} has non-finite values in unflagged rows: {redo}"
                 for name in ("states", "target") if name in disagree]
    if z_max > ABSURD_Z:
        problems.append(f"standardised states reach {z_max:.3g} (feature "
                        f"{stats.get('features', ['?'] * len(mean))[z_feature]}, std {std[z_feature]:.3g} on "
                        f"{stats.get('computed_on')}): the statistics do not describe this split; rerun "
                        f"`{advice.capsprep('states', split=split, out=out, overwrite=True)}` with --stats-split "
                        f"naming a split with spread, then {redo}")
    return problems


def verify(out, split: str) -> tuple[list[str], list[str]]:
    """(summary lines, problems) for one split."""
    summary = []
    tables, problems = check_parquet(out, split)
    for stage, entries in tables.items():
        summary.append(f"{stage:<10} {len(entries):>7} rows, schema and page checksums ok")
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
    if "states" in tables and len(tables["states"]) != len(index):
        problems.append(f"states has {len(tables['states'])} rows, the render store {len(index)}: {redo}")
    elif "states" in tables and tables["states"] != Entries(index.entry):
        problems.append(f"the render store's entries are not the states' entries: {redo}")
    if location.is_file(layout.table(out, "baselines", split)):
        try:
            preds = read_baselines(out, split, grp.attrs["store_id"])
            summary.append(f"{'baselines':<10} {len(next(iter(preds.values()))):>7} rows, belong to this store")
        except CapsprepError as e:
            problems.append(str(e))
    return summary, problems
