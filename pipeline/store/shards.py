"""The folder side of the shard writer every sharded store shares (render/, raster/): build, resume, swap in
(`commit.py` holds the interface, its object-store side, and `commit_shard`, which both sides share).

The protocol:
- a store is built in a hidden partial folder beside its final path; the previous complete store
  stays readable until the new one is finished and renamed over it;
- each shard is written by one worker into a private temporary array and committed by renaming
  its shard files into the partial store, then renaming a marker into `.committed/`: a shard
  counts iff its marker exists, so a killed run (even kill -9) resumes shard by shard and a
  half-committed shard is simply rewritten;
- the index is written last, and the store and its index are swapped in together.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import signal
from collections.abc import Callable
from pathlib import Path

import numpy as np
import zarr

from capsprep.pipeline.errors import CapsprepError, spelled
from capsprep.pipeline.store import parquet
from capsprep.pipeline.store.atomic import tmp_dir

TMP_PREFIX = ".tmp-shard-"  # a worker's private copy of the shard it writes, inside the partial store
COMMITTED = ".committed"  # a shard's marker folder: a shard counts iff its marker is there


def committed(partial: Path, n_shards: int) -> set[int]:
    return {i for i in range(n_shards) if (partial / COMMITTED / str(i)).is_file()}


def attrs_of(path: Path) -> dict:
    try:
        return dict(zarr.open_group(path, mode="r").attrs)
    except Exception:
        return {}


def open_partial(partial: Path, inputs_hash: str, overwrite: bool, create: Callable[[Path], None]) -> None:
    """Reuse a partial store made from the same inputs (resume); otherwise start a new one with `create`."""
    if partial.is_symlink():
        raise CapsprepError(f"{partial} is a symbolic link, not a store of ours: remove it")
    if partial.exists() and (overwrite or attrs_of(partial).get("inputs_hash") != inputs_hash):
        shutil.rmtree(partial)
    if not partial.exists():
        partial.parent.mkdir(parents=True, exist_ok=True)
        create(partial)
        (partial / COMMITTED).mkdir()
    else:  # resuming: this run holds the stage's lock, so no worker of another writes here now
        remove_leftovers(partial)


def other_inputs(final, stored: dict, config: dict | None) -> CapsprepError:
    """Why a store is not this run's, in one line: the options whose values differ from the store's (as
    --option-name: the store's -> this run's), else its schema, else its input table."""
    was = stored.get("config") or {}
    config = None if config is None else json.loads(json.dumps(config, default=str))  # tuples as the store's lists
    changed = [k for k in sorted(set(was) | set(config or {})) if config is not None and was.get(k) != config.get(k)]
    if changed:
        what = ", ".join(f"--{k.replace('_', '-')} {_shown(was.get(k))} in the store, {_shown(config.get(k))} now"
                         for k in changed)
    elif config is None:  # nothing to compare the options with
        what = f"its options, its schema (v{stored.get('schema_version')}) or its input differ from this run's"
    else:
        what = (f"the same options; schema v{stored.get('schema_version')}, or its input table changed since (the "
                f"stage before was rerun)")
    return CapsprepError(f"{final} was written with other options or inputs ({what}); pass --overwrite to "
                         f"replace it")


def _shown(v) -> str:
    return ",".join(map(str, v)) if isinstance(v, (list, tuple)) else str(v)


def check_final(final: Path, index: Path, pending: Path, inputs_hash: str, overwrite: bool,
                config: dict | None = None) -> bool:
    """True when `final` is complete, made from these inputs and paired with its index (nothing to do); raises
    when it is another config's. A run killed between swap-in's two renames leaves the new store beside the old
    index: the store_ids tell, and the pending index, when it is the store's, finishes the swap. An index that
    is missing or another store's (and no pending one) means the pair is built again."""
    if not final.exists() or overwrite:
        return False
    attrs = attrs_of(final)
    if attrs.get("inputs_hash") != inputs_hash:
        raise other_inputs(final, attrs, config)
    store_id = attrs.get("store_id")
    if store_id is not None and _store_id_of(index) == store_id:
        return True
    if store_id is not None and _store_id_of(pending) == store_id:
        os.replace(pending, index)
        return True
    return False


def _store_id_of(index: Path) -> str | None:
    meta = parquet.read_meta(index) if index.is_file() else None
    return (meta or {}).get("store_id")


def _quiet_worker() -> None:
    """A forked worker leaves signals to the parent: it would inherit run_cli's SIGTERM handler, and the
    pool's own shutdown (terminate() sends SIGTERM) then printed 'Process ForkPoolWorker-1: ... Interrupted'
    from workers that were simply done. SIGTERM ends a worker at once; Ctrl-C, which the terminal sends to
    the whole process group, is the parent's to handle (it stops the pool)."""
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def run_tasks(fn: Callable, tasks: list, workers: int, desc: str, progress: bool, total: int, size: Callable,
              unit: str = "sample") -> list:
    """fn over tasks (forked workers when > 1, never more than tasks), with one progress bar of `total` units
    (`size` of a result)."""
    from capsprep.pipeline.progress import bar as progress_bar

    results = []
    with progress_bar(total, desc, unit, progress) as bar:
        if workers > 1 and len(tasks) > 1:
            with mp.get_context("fork").Pool(min(workers, len(tasks)), initializer=_quiet_worker) as pool:
                for res in pool.imap_unordered(fn, tasks):
                    bar.update(size(res))
                    results.append(res)
        else:
            for task in tasks:
                res = fn(task)
                bar.update(size(res))
                results.append(res)
    return results


def leftovers(store: Path) -> list[Path]:
    """Temporary shards in a store folder: a worker that died mid-shard (a fork, a Dask worker, the whole
    run) leaves its private copy behind; its shard was never committed, or was committed by another."""
    return sorted(p for p in Path(store).glob(f"{TMP_PREFIX}*"))


def remove_leftovers(store: Path) -> None:
    for p in leftovers(store):
        if p.is_symlink():  # never followed: only the link goes
            p.unlink()
        else:
            shutil.rmtree(p, ignore_errors=True)


def swap_in(partial: Path, final: Path, tmp_index: Path, index: Path) -> None:
    """Replace the old store and index by the finished ones (the old store is kept until the rename).
    Every shard is committed by now, so a temporary shard still there is a dead worker's: it never
    reaches the final store."""
    shutil.rmtree(partial / COMMITTED, ignore_errors=True)
    remove_leftovers(partial)
    old = None
    if final.exists():
        old = tmp_dir(final, "old")  # empty: final renames onto it
        os.replace(final, old)
    os.replace(partial, final)
    # A kill here leaves the new store beside the old index: `check_final` sees their store_ids differ
    # and finishes this rename from the pending index.
    os.replace(tmp_index, index)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def du(path: Path) -> int:
    return sum(p.stat().st_size for p in Path(path).rglob("*") if p.is_file())


# The most decoded bytes one read takes. glibc serves an allocation from its heap, reused, below an adaptive
# threshold that stops growing at 32 MB, and maps anything larger fresh from the kernel, page faults and all. A
# whole 7-layer shard (256 x 143 kB = 37 MB) was mapped anew at every read, and its faults were half the read:
# 42-47 ms a shard whole, 23-25 ms read in halves (850 scenes' train, 2026-12-25).
READ_BYTES = 24 << 20


def rows_per_read(shard_samples: int, chunk_rows: int, row_bytes: int, budget: int | None = None) -> int:
    """The rows one read takes: whole inner chunks (none decoded twice), a divisor of the shard (a read never
    straddles two), and at most `budget` decoded bytes (READ_BYTES) where one chunk allows it."""
    budget = READ_BYTES if budget is None else budget
    fits = [k for k in range(chunk_rows, shard_samples + 1, chunk_rows)
            if shard_samples % k == 0 and k * row_bytes <= budget]
    return max(fits, default=min(chunk_rows, shard_samples))


def per_read(arr: zarr.Array, shard_samples: int) -> int:
    """The rows one read of `arr` takes: `rows_per_read` of its inner chunks and its row's decoded bytes."""
    return rows_per_read(shard_samples, arr.chunks[0], arr.nbytes // max(1, arr.shape[0]))


def read_rows(grp: zarr.Group, name: str, lo: int, hi: int, redo) -> np.ndarray:
    """Rows lo:hi of one array of a sharded store. Every chunk carries a CRC32C (and so does every
    shard index): damaged bytes raise here, named by array, shard and rows, never read as data.
    `redo`: the command that rewrites the store, or a function that builds it (only when damage is found)."""
    try:
        return grp[name][lo:hi]
    except Exception as e:
        s = int(grp.attrs["shard_samples"])
        bad = lo // s
        for shard in range(lo // s, (hi - 1) // s + 1):  # which shard it was
            try:
                grp[name][max(lo, shard * s):min(hi, (shard + 1) * s)]
            except Exception:
                bad = shard
                break
        raise CapsprepError(f"{grp.store_path} is damaged: array {name}, shard {bad} (rows {bad * s}-"
                            f"{min((bad + 1) * s, grp[name].shape[0]) - 1}): {str(e).splitlines()[0][:80]}; "
                            f"rerun `{spelled(redo)}`") from None
