"""Several stores in one run (`fit --also-train OUT:SPLIT[@WEIGHT],...`): the run's training split and other
stores' splits streamed as one, each sample tagged with its store.

- A store of weight w gives round(w x n) of its n samples an epoch: floor(w) whole passes and a seeded share of
  the rest, drawn anew each epoch (the run's own split has weight 1: every sample once).
- The epoch's sequence is every pass's shards in its own seeded permutation, one pass after another; it is dealt
  over ranks and DataLoader workers as a single store's is (`stream.deal`): every rank yields the same number of
  samples, every sample of a pass at least once over the ranks (exactly once in one process).
- A reader interleaves its passes at random in proportion to what each has left, so that every batch mixes the
  stores as their sizes and weights say.
- Rows become global ids: store k's row r is `offsets[k] + r` (`source_of` turns them back), so a run's records
  (the non-finite batch, the samples per store an epoch) say which store a sample came from.
- Every store is standardised with the run's statistics (its own training split's): the network reads one
  scale of states whatever the store.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from torch.utils.data import IterableDataset

from capsprep.pipeline.config import SPLITS
from capsprep.pipeline.errors import CapsprepError
from capsprep.train.data.stream import Epochs, ShardStream, SplitData, deal, epoch_sequence, per_rank, reader_index

MAX_WEIGHT = 100.0  # passes of one store an epoch: more is a typo, and its epoch would hold the rows that many times


def parse_spec(spec: str) -> tuple[str, str, float]:
    """"OUT:SPLIT[@WEIGHT]" -> (OUT, SPLIT, WEIGHT); OUT may be a URL (its own colons are kept)."""
    body, _, weight = spec.rpartition("@") if "@" in spec.rsplit(":", 1)[-1] else (spec, "", "")
    out, sep, split = body.rpartition(":")
    if not sep or not out or split not in SPLITS:
        raise CapsprepError(f"--also-train {spec!r}: expected OUT:SPLIT or OUT:SPLIT@WEIGHT with SPLIT one of "
                            f"{', '.join(SPLITS)} (e.g. data/other:train@0.5)")
    try:
        w = float(weight) if weight else 1.0
    except ValueError:
        raise CapsprepError(f"--also-train {spec!r}: the weight {weight!r} is not a number") from None
    if not math.isfinite(w) or not 0 < w <= MAX_WEIGHT:
        raise CapsprepError(f"--also-train {spec!r}: a weight must be a finite number in (0, {MAX_WEIGHT:g}], "
                            f"got {weight}")
    return out, split, w


def samples_of(n: int, weight: float, spec: str) -> int:
    """Samples an epoch of a store of n samples at `weight`: round(weight x n), refused when that is none."""
    k = int(weight) * n + _share(n, weight)
    if k == 0:
        raise CapsprepError(f"--also-train {spec}: weight {weight:g} of its {n} samples gives none an epoch: "
                            f"use a weight of at least {1 / n:.3g}")
    return k


def _share(n: int, weight: float) -> int:
    """The samples of the partial pass: round(weight x n) less the whole passes (rounding the fraction's share
    alone gives one fewer at a half: 1.5 x 173 is 260, 173 + round(86.5) only 259)."""
    return int(round(weight * n)) - int(weight) * n


def check_compatible(primary: SplitData, other: SplitData, spec: str) -> None:
    """The same layers, chunk geometry and shard kind as the run's own store: one network reads them all."""
    for key in ("layer_names", "centre_px", "extent_m", "px_per_m", "out_px", "dims"):
        a, b = primary.attrs.get(key), other.attrs.get(key)
        if a != b:
            raise CapsprepError(f"--also-train {spec}: its {key} is {b}, the run's training store's {a}: render it "
                                f"with the same options")
    if other.source != "render" or primary.source != "render":
        raise CapsprepError(f"--also-train {spec}: several stores are mixed for models that read our layers or "
                            f"none (the devkit's raster is one store a run)")


def standardised_with(data: SplitData, mean: np.ndarray, std: np.ndarray) -> SplitData:
    return dataclasses.replace(data, stats_mean=mean, stats_std=std)


def pass_rows(rows: np.ndarray, weight: float, seed: int, epoch: int, store: int) -> list[np.ndarray]:
    """The rows of each pass of an epoch: floor(weight) whole passes, then a seeded share of the rest (its
    draw the same on every rank and worker, another each epoch)."""
    passes = [rows] * int(weight)
    if (k := _share(len(rows), weight)) > 0:
        pick = np.random.default_rng([seed, epoch, store, 3]).choice(len(rows), size=k, replace=False)
        passes.append(np.sort(rows[pick]))
    return passes


class Mixture(IterableDataset):
    """The run's stream (store 0, weight 1) and other stores' (each with its weight), yielded as one stream of
    (global id, layers, states, target); a ShardStream to the loop (`loader`, `set_epoch`, `len`)."""

    def __init__(self, streams: list[ShardStream], weights: list[float], sizes: list[int], labels: list[str]):
        self.streams, self.weights, self.labels = streams, weights, labels
        self.offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        first = streams[0]
        self.mean, self.std, self.centre, self.seed = first.mean, first.std, first.centre, first.seed
        self.rank, self.world, self.drop_last, self.batch_size = first.rank, first.world, first.drop_last, 1
        self.shards = np.arange(sum(len(s.shards) for s in streams))  # what the loader caps its workers by
        self.rows = first.rows  # the run's own rows (what the model's statistics come from)
        self.epochs = Epochs()

    def set_epoch(self, epoch: int) -> None:
        self.epochs.set(epoch)

    @property
    def epoch(self) -> int:
        return self.epochs.current

    def _total(self, epoch: int) -> int:
        return sum(sum(len(r) for r in pass_rows(s.rows, w, self.seed, epoch, k))
                   for k, (s, w) in enumerate(zip(self.streams, self.weights)))

    def __len__(self) -> int:
        """Samples this rank yields this epoch (every rank the same)."""
        return per_rank(self._total(self.epoch), self.world, self.drop_last)

    def source_of(self, ids) -> np.ndarray:
        """The store (0: the run's own) of each global id."""
        return np.searchsorted(self.offsets, np.asarray(ids), side="right") - 1

    def _sequence(self, epoch: int) -> tuple[list[tuple[int, int, int]], np.ndarray, np.ndarray]:
        """(each pass's (store, seed, epoch key), the epoch's sequence as pass numbers and rows): every pass's
        shards in their own permutation (another deal and order for each pass), one pass after another."""
        keys, tags, seq = [], [], []
        for k, (s, w) in enumerate(zip(self.streams, self.weights)):
            for p, rows in enumerate(pass_rows(s.rows, w, self.seed, epoch, k)):
                key = (k, s.seed + 7919 * k, epoch * 64 + p)
                seq.append(epoch_sequence(rows, s.s, key[1], key[2], s.shuffle))
                tags.append(np.full(len(rows), len(keys), np.int64))
                keys.append(key)
        cat = (lambda a: np.concatenate(a)) if seq else (lambda a: np.zeros(0, np.int64))
        return keys, cat(tags), cat(seq)

    def __iter__(self):
        epoch = self.epochs.begin()
        keys, tags, seq = self._sequence(epoch)
        worker, workers = reader_index()
        mine = deal(len(seq), self.rank, self.world, worker, workers, self.batch_size, self.drop_last)
        tags, seq = tags[mine], seq[mine]
        left = np.bincount(tags, minlength=len(keys)).astype(np.int64)
        me = self.rank * workers + worker
        iters = [self.streams[k].samples(seq[tags == j], (seed, e, me)) for j, (k, seed, e) in enumerate(keys)]
        rng = np.random.default_rng([self.seed, epoch, me, 4])
        while left.sum() > 0:
            j = int(rng.choice(len(iters), p=left / left.sum()))
            row, *rest = next(iters[j])
            left[j] -= 1
            yield (int(self.offsets[keys[j][0]] + row), *rest)
