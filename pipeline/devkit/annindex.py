"""All annotations grouped by instance and sorted by time, in flat arrays; cached on disk.

Built once per dataset (one C-level pass over the devkit's `sample_annotation` table) and saved as a
folder of `.npy` files keyed by a hash of the tables. A split maps the cache (`np.load(mmap_mode="r")`)
and copies out its own instances' rows only (`of_instances`), so a stage holds its split's annotations,
not the dataset's. An entry then becomes a few array slices: no prev/next pointer is walked.

Instance and sample ids are the ranks of their tokens, and the token arrays are stored sorted, so a token
becomes an id by a binary search of the mapped array: no dictionary over every token is built.
"""

from __future__ import annotations

import io
import os
from dataclasses import dataclass, fields, replace
from operator import itemgetter
from pathlib import Path

import numpy as np

from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.geometry import valid_quaternion, yaw_from_quaternion
from capsprep.pipeline.store.atomic import atomic_dir, write_bytes

# bumped when what the index holds changes (2: NaN yaw for no rotation, BAD_TIME; 3: a folder of .npy, ids
# are token ranks): old caches miss
INDEX_VERSION = 3
BAD_TIME = -1  # a sample whose timestamp is not a positive whole number of microseconds


@dataclass
class AnnotationIndex:
    t_us: np.ndarray  # (A,) int64, grouped by instance (in table order), sorted by time; BAD_TIME where the
    #                   sample's timestamp is not one
    xy: np.ndarray  # (A, 2)
    yaw: np.ndarray  # (A,) NaN where the rotation is no rotation (not 4 finite numbers, or all zero)
    size: np.ndarray  # (A, 3) width, length, height
    inst: np.ndarray  # (A,) instance id: the rank of its token in instance_tokens
    sample: np.ndarray  # (A,) sample id: the rank of its token in sample_tokens
    instance_tokens: np.ndarray  # (I,) str, sorted
    sample_tokens: np.ndarray  # (S,) str, sorted
    first_row: np.ndarray  # (I,) the row of each instance's first annotation (its rows run on from it)
    n_rows: np.ndarray  # (I,) how many annotations each instance has

    def instance_ids(self, tokens) -> np.ndarray:
        """The id of each instance token; -1 for a token the tables do not have."""
        return _ranks(self.instance_tokens, tokens)

    def of_instances(self, tokens) -> AnnotationIndex:
        """An in-memory index of these instances' annotations only (same ids): what a split needs. From a saved
        index only those rows are read."""
        ids = np.unique(self.instance_ids(tokens))
        ids = ids[ids >= 0]
        lo, n = np.asarray(self.first_row[ids]), np.asarray(self.n_rows[ids])
        order = np.argsort(lo)  # read the file front to back: a split's instances lie together in table order
        lo, n = lo[order], n[order]
        per_row = {k: _gather_runs(getattr(self, k), lo, n) for k in _PER_ROW}
        first = np.zeros(len(self.first_row), np.int64)
        first[ids[order]] = np.cumsum(n) - n
        count = np.zeros(len(self.n_rows), np.int64)
        count[ids[order]] = n
        return replace(self, **per_row, first_row=first, n_rows=count)

    def rows_of(self, instance_tokens, sample_tokens) -> np.ndarray:
        """Flat row of each (instance, sample) pair; -1 where the index has no such annotation.

        Tokens become ids by binary search over the sorted token arrays; the pair lookup is a
        searchsorted over integer keys, so the cost per entry stays in C.
        """
        n_s = max(len(self.sample_tokens), 1)
        ii, ss = self.instance_ids(instance_tokens), _ranks(self.sample_tokens, sample_tokens)
        n = len(ii)
        if len(self.inst) == 0:
            return np.full(n, -1, np.int64)
        keys = self.inst * n_s + self.sample
        order = np.argsort(keys, kind="stable")
        sorted_keys = keys[order]
        want = ii * n_s + ss
        pos = np.clip(np.searchsorted(sorted_keys, want), 0, len(keys) - 1)
        hit = (ii >= 0) & (ss >= 0) & (sorted_keys[pos] == want)
        return np.where(hit, order[pos], -1)

    def save(self, path: Path) -> None:
        """One `.npy` per array in a folder that appears whole or not at all."""
        with atomic_dir(path, overwrite=True) as tmp:
            for f in fields(self):
                # through Python's write, which says why a write fails (numpy's says "n requested and m written")
                buf = io.BytesIO()
                np.save(buf, np.ascontiguousarray(getattr(self, f.name)), allow_pickle=False)
                write_bytes(tmp / f"{f.name}.npy", buf.getvalue())

    @classmethod
    def load(cls, path: Path, mmap: bool = True) -> AnnotationIndex:
        """The saved index, its arrays mapped from the files (read only as they are touched) unless `mmap` is off."""
        arrays = {f.name: np.load(Path(path) / f"{f.name}.npy", mmap_mode="r" if mmap else None, allow_pickle=False)
                  for f in fields(cls)}
        lengths = {len(arrays[k]) for k in _PER_ROW}
        if len(lengths) != 1 or len(arrays["first_row"]) != len(arrays["instance_tokens"]):
            raise ValueError(f"the index at {path} has arrays of different lengths")
        return cls(**arrays)


_PER_ROW = ("t_us", "xy", "yaw", "size", "inst", "sample")


def _gather_runs(a: np.ndarray, lo: np.ndarray, n: np.ndarray) -> np.ndarray:
    """The rows lo[k] .. lo[k] + n[k] of `a`, run after run, as a new array. A mapped array is read run by run
    from its file: touching its pages instead would map their neighbours too (the kernel's fault-around), and
    a split's rows, spread over the file, would bring most of the dataset's index into memory."""
    row_bytes = a.dtype.itemsize * int(np.prod(a.shape[1:], dtype=np.int64))
    if not (isinstance(a, np.memmap) and a.flags.c_contiguous  # the whole mapped file, not a view of it
            and a.offset + len(a) * row_bytes == os.stat(a.filename).st_size):
        return a[np.repeat(lo - np.cumsum(n) + n, n) + np.arange(n.sum())]
    starts = np.flatnonzero(np.r_[True, lo[1:] != (lo + n)[:-1]])  # runs that follow each other are read as one
    ends = np.r_[starts[1:], len(lo)]
    out = np.empty((int(n.sum()), *a.shape[1:]), a.dtype)
    at = 0
    with open(a.filename, "rb") as f:
        for s, e in zip(starts.tolist(), ends.tolist()):
            count = int(n[s:e].sum())
            f.seek(a.offset + int(lo[s]) * row_bytes)
            got = f.readinto(memoryview(out[at:at + count]).cast("B"))
            if got != count * row_bytes:
                raise ValueError(f"{a.filename} is shorter than its header says")
            at += count
    return out


def _ranks(sorted_tokens: np.ndarray, tokens) -> np.ndarray:
    """Position of each token in `sorted_tokens`; -1 where it is not there."""
    q = np.asarray(list(tokens) if not isinstance(tokens, np.ndarray) else tokens, dtype=str)
    if len(sorted_tokens) == 0 or len(q) == 0:
        return np.full(len(q), -1, np.int64)
    pos = np.clip(np.searchsorted(sorted_tokens, q), 0, len(sorted_tokens) - 1)
    return np.where(sorted_tokens[pos] == q, pos, -1).astype(np.int64)


def build(nusc) -> AnnotationIndex:
    """One pass over the table, the per-annotation work in C (`map`, `itemgetter`, dict lookups)."""
    anns = nusc.sample_annotation
    n = len(anns)
    sample_t = {s["token"]: s["timestamp"] for s in nusc.sample}
    sample_tokens = _sorted_tokens(sample_t)
    sample_ids = dict(zip(sample_tokens.tolist(), range(len(sample_tokens))))
    if n == 0:
        e = np.zeros(0)
        i = e.astype(np.int64)
        return AnnotationIndex(i, e.reshape(0, 2), e, e.reshape(0, 3), i, i, _sorted_tokens([]), sample_tokens, i, i)
    fields = ("sample_token", "instance_token", "translation", "rotation", "size")
    try:
        sample_tok, inst_tok, trans, rot, size = zip(*map(itemgetter(*fields), anns))
    except (KeyError, TypeError):
        bad = next(a for a in anns if not isinstance(a, dict) or not all(f in a for f in fields))
        missing = [f for f in fields if not isinstance(bad, dict) or f not in bad]
        raise CapsprepError(f"a sample_annotation record ({bad.get('token', '?') if isinstance(bad, dict) else bad!r}) "
                            f"lacks {', '.join(missing)}: the table is malformed") from None
    sample_t = {tok: _timestamp(v) for tok, v in sample_t.items()}
    t = np.fromiter(map(sample_t.__getitem__, sample_tok), np.int64, n)
    smp = np.fromiter(map(sample_ids.__getitem__, sample_tok), np.int64, n)
    instance_tokens = _sorted_tokens(set(inst_tok))
    ids = dict(zip(instance_tokens.tolist(), range(len(instance_tokens))))
    inst = np.fromiter(map(ids.__getitem__, inst_tok), np.int64, n)
    xy = numbers(trans, 3)[:, :2]
    q = numbers(rot, 4)
    yaw = np.where(valid_quaternion(q), yaw_from_quaternion(np.nan_to_num(q)), np.nan)
    wlh = numbers(size, 3)
    # grouped by instance in the order the table first names it (a split's instances then lie together), by time
    # within an instance
    _, first_seen = np.unique(inst, return_index=True)
    appearance = np.empty(len(first_seen), np.int64)
    appearance[np.argsort(first_seen)] = np.arange(len(first_seen))
    order = np.lexsort((t, appearance[inst]))
    inst = inst[order]
    n_rows = np.bincount(inst, minlength=len(instance_tokens))
    first_row = np.full(len(instance_tokens), 0, np.int64)
    starts = np.flatnonzero(np.r_[True, inst[1:] != inst[:-1]])
    first_row[inst[starts]] = starts
    return AnnotationIndex(t[order], xy[order], yaw[order], wlh[order], inst, smp[order], instance_tokens,
                           sample_tokens, first_row, n_rows)


def _sorted_tokens(tokens) -> np.ndarray:
    """Unique tokens, sorted, as a numpy string array as wide as the longest (nothing is cut short)."""
    return np.array(sorted(set(map(str, tokens))), dtype=str) if tokens else np.zeros(0, "U32")


def numbers(values, k: int) -> np.ndarray:
    """(n, k) floats from n records' lists of k numbers (one C-level conversion when all are well formed);
    a record that is not k numbers is a row of NaN, which the stages skip with a reason."""
    try:
        return np.array(values, dtype=float).reshape(len(values), k)
    except (ValueError, TypeError):
        return np.array([_row(v, k) for v in values], dtype=float).reshape(len(values), k)


def _row(v, k: int) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=float).reshape(-1)
    except (ValueError, TypeError):
        return np.full(k, np.nan)
    return a if a.shape == (k,) else np.full(k, np.nan)


def _timestamp(v) -> int:
    """A sample's timestamp in microseconds, or BAD_TIME when it is not a positive whole number."""
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v <= 0 or v != int(v) \
            or v > 2**62:
        return BAD_TIME
    return int(v)


def cached(nusc, cache_dir: Path, tables_hash: str) -> tuple[AnnotationIndex, bool]:
    """The index of these tables, mapped from `cache_dir` when present (returns it and whether it was cached)."""
    path = Path(cache_dir) / f"annotations-v{INDEX_VERSION}-{tables_hash}"
    if path.is_dir():
        try:
            return AnnotationIndex.load(path), True
        except (OSError, ValueError, KeyError):
            pass  # a damaged cache is rebuilt (the save replaces the folder), never trusted
    idx = build(nusc)
    idx.save(path)
    return idx, False
