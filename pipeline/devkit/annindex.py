"""All annotations grouped by instance and sorted by time, in flat arrays; cached on disk.

Built once per dataset (one C-level pass over the devkit's `sample_annotation` table) and saved
as `.npz` keyed by a hash of the tables, so every split and every rerun after the first loads it
in milliseconds. An entry then becomes a few array slices: no prev/next pointer is walked.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from itertools import repeat
from operator import itemgetter
from pathlib import Path

import numpy as np

from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.geometry import valid_quaternion, yaw_from_quaternion
from capsprep.pipeline.store.atomic import write_bytes

INDEX_VERSION = 2  # bumped when what the index holds changes (2: NaN yaw for no rotation, BAD_TIME): old caches miss
BAD_TIME = -1  # a sample whose timestamp is not a positive whole number of microseconds


@dataclass
class AnnotationIndex:
    t_us: np.ndarray  # (A,) int64, sorted by (instance, time); BAD_TIME where the sample's timestamp is not one
    xy: np.ndarray  # (A, 2)
    yaw: np.ndarray  # (A,) NaN where the rotation is no rotation (not 4 finite numbers, or all zero)
    size: np.ndarray  # (A, 3) width, length, height
    inst: np.ndarray  # (A,) instance id
    sample: np.ndarray  # (A,) sample id
    instance_tokens: np.ndarray  # (I,) str: token of each instance id
    sample_tokens: np.ndarray  # (S,) str: token of each sample id

    def rows_of(self, instance_tokens, sample_tokens) -> np.ndarray:
        """Flat row of each (instance, sample) pair; -1 where the tables have no such annotation.

        Tokens become integer ids through two small dicts; the pair lookup is a searchsorted
        over integer keys, so the cost per entry stays in C.
        """
        n_s = max(len(self.sample_tokens), 1)
        inst_id = dict(zip(self.instance_tokens.tolist(), range(len(self.instance_tokens))))
        sample_id = dict(zip(self.sample_tokens.tolist(), range(len(self.sample_tokens))))
        n = len(instance_tokens)
        ii = np.fromiter(map(inst_id.get, instance_tokens, repeat(-1)), np.int64, n)
        ss = np.fromiter(map(sample_id.get, sample_tokens, repeat(-1)), np.int64, n)
        keys = self.inst * n_s + self.sample
        order = np.argsort(keys, kind="stable")
        want = ii * n_s + ss
        if len(keys) == 0:
            return np.full(n, -1, np.int64)
        pos = np.clip(np.searchsorted(keys[order], want), 0, len(keys) - 1)
        hit = (ii >= 0) & (ss >= 0) & (keys[order][pos] == want)
        return np.where(hit, order[pos], -1)

    def save(self, path: Path) -> None:
        # Built in memory, written in one call: np.savez leaves its ZipFile open when a write fails
        # (a full disk), and that ZipFile's finaliser then prints a traceback at exit.
        buf = io.BytesIO()
        np.savez(buf, **{k: getattr(self, k) for k in self.__dataclass_fields__})
        write_bytes(path, buf.getvalue())

    @classmethod
    def load(cls, path: Path) -> AnnotationIndex:
        with np.load(path, allow_pickle=False) as z:
            return cls(**{k: z[k] for k in cls.__dataclass_fields__})


def build(nusc) -> AnnotationIndex:
    """One pass over the table, the per-annotation work in C (`map`, `itemgetter`, dict lookups)."""
    anns = nusc.sample_annotation
    n = len(anns)
    sample_t = {s["token"]: s["timestamp"] for s in nusc.sample}
    sample_ids = {tok: i for i, tok in enumerate(sample_t)}
    if n == 0:
        e = np.zeros(0)
        return AnnotationIndex(e.astype(np.int64), e.reshape(0, 2), e, e.reshape(0, 3), e.astype(np.int64),
                               e.astype(np.int64), e.astype("U32"), np.array(list(sample_ids), dtype="U32"))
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
    ids = {tok: i for i, tok in enumerate(dict.fromkeys(inst_tok))}
    inst = np.fromiter(map(ids.__getitem__, inst_tok), np.int64, n)
    xy = numbers(trans, 3)[:, :2]
    q = numbers(rot, 4)
    yaw = np.where(valid_quaternion(q), yaw_from_quaternion(np.nan_to_num(q)), np.nan)
    wlh = numbers(size, 3)
    order = np.lexsort((t, inst))
    return AnnotationIndex(t[order], xy[order], yaw[order], wlh[order], inst[order], smp[order],
                           np.array(list(ids), dtype="U32"), np.array(list(sample_ids), dtype="U32"))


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
    """The index of these tables, from `cache_dir` when present (returns it and whether it was cached)."""
    path = Path(cache_dir) / f"annotations-v{INDEX_VERSION}-{tables_hash}.npz"
    if path.is_file():
        try:
            return AnnotationIndex.load(path), True
        except (OSError, ValueError, KeyError):
            path.unlink(missing_ok=True)  # a damaged cache is rebuilt, never trusted
    idx = build(nusc)
    idx.save(path)
    return idx, False
