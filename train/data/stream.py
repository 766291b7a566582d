"""Streaming the rendered shards into training: an epoch's shards dealt over ranks and workers, a bounded
shuffle buffer.

Reads only capsprep's stores (`render/<split>.zarr` + its Parquet index, and for MTP / CoverNet the
devkit's raster in `raster/<split>.zarr`, row for row the same samples) and the statistics in
their attributes. Every unflagged sample is yielded exactly once per epoch whatever the worker
count in one process; over ranks, every rank the same number (`deal`: DistributedSampler's rule).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import zarr
from torch.utils.data import IterableDataset, get_worker_info

from capsprep.pipeline.config import StatesConfig
from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.store import advice, location, readers, shards
from capsprep.pipeline.store.readers import open_store, read_rows
from capsprep.train.data import augment as augment_module
from capsprep.train.data import transfer


@dataclass
class SplitData:
    """What the loop needs from one split's store, without the layer pixels."""

    path: Path | str  # the store's folder, or its published version's URL (readers.version_of)
    index: object  # pandas DataFrame (the render index)
    rows: np.ndarray  # rows used (unflagged by default), ascending
    shard_samples: int
    stats_mean: np.ndarray
    stats_std: np.ndarray  # what the states are divided by: the statistics' scale (std, or 1 where it has none)
    attrs: dict
    source: str = "render"  # "render": our layers and states; "raster": the devkit's images and state vector
    out: object = None  # the OUT it was read from: what a message's suggested command names
    # the store's layers a model reads, by position in its layer axis (`with_layers`); None: all, in its order
    layer_index: tuple[int, ...] | None = None
    # the version of each store it reads, by kind (readers.version_id: a folder's store_id, a bucket's snapshot):
    # what a run records and compares to see that none was written again under it
    versions: dict = dataclasses.field(default_factory=dict)


def with_layers(data: SplitData, names) -> SplitData:
    """`data` read as the layers `names`, by name and in that order (a subset of the store's, or all of them in
    another order); refused in one line when the store lacks one. The model's input channels are then the same
    whatever else the store holds."""
    names = tuple(names)
    have = tuple(data.attrs.get("layer_names", ()))
    if data.source != "render" or not names or names == have:
        return dataclasses.replace(data, layer_index=None)
    missing = [n for n in names if n not in have]
    if missing:
        raise CapsprepError(f"{data.path} holds the layers {','.join(have) or 'none'}, not {','.join(missing)}: render "
                            f"it with --layers {','.join(names)} (or more), or train on the layers it has")
    return dataclasses.replace(data, layer_index=tuple(have.index(n) for n in names))


def load_split(out, split: str, include_flagged: bool = False, source: str = "render") -> SplitData:
    if source == "raster":
        return _raster_split(out, split, include_flagged)
    grp, index = open_store(out, split)
    stats = grp.attrs.get("stats")
    if not stats or "mean" not in stats:
        raise CapsprepError(f"{split} store has no standardisation statistics: rerun "
                            f"`{advice.capsprep('states', split=split, out=out, overwrite=True)}` and "
                            f"`{advice.capsprep('render', split=split, out=out, overwrite=True)}`")
    ok = np.ones(len(index), bool) if include_flagged else index.map_ok.to_numpy()
    rows = np.flatnonzero(ok)
    if len(rows) == 0:
        raise CapsprepError(f"split {split} has no samples left after the broken-map filter")
    states = StatesConfig()
    scale = stats.get("scale", states.scale(stats["std"]))  # stores written before the scale was recorded
    mean, scale = states.checked(stats["mean"], scale, f"the {split} store")
    where = readers.version_of(out, "render", split)
    return SplitData(where, index, rows, int(grp.attrs["shard_samples"]), mean, scale, dict(grp.attrs), out=out,
                     versions={"render": readers.version_id(where, grp.attrs["store_id"])})


def _raster_split(out, split: str, include_flagged: bool) -> SplitData:
    """The raster store as a split. Its rows are the render store's, so its identity (store_id, which the
    baselines are checked against) and statistics are the render store's too. The devkit's state
    vector is fed raw: mean 0, std 1."""
    grp, index, render = readers.open_raster(out, split)
    ok = np.ones(len(index), bool) if include_flagged else index.map_ok.to_numpy()
    attrs = {**dict(grp.attrs), "raster_store_id": grp.attrs["store_id"], "store_id": render.attrs["store_id"]}
    where = readers.version_of(out, "raster", split)
    versions = {"render": readers.version_id(readers.version_of(out, "render", split), render.attrs["store_id"]),
                "raster": readers.version_id(where, grp.attrs["store_id"])}
    return SplitData(where, index, np.flatnonzero(ok), int(grp.attrs["shard_samples"]), np.zeros(4, np.float32),
                     np.ones(4, np.float32), attrs, source="raster", out=out, versions=versions)


def read_inputs(grp, source: str, lo: int, hi: int, images: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(inputs, states, targets) of rows lo:hi: layers [n, T, 5, P, P] and states [n, T, 5], or the devkit's
    images [n, 3, H, W] and [velocity, acceleration, heading change rate, yaw] [n, 4]. images=False reads
    no pixels (inputs: [n, 0]): the layers are ~99 % of what a shard holds."""
    # One read per run (a shard, or a piece of one: `shards.per_read`). zarr decodes inner chunks one at a time by
    # default; batches of 16 made a shard read ~3x faster (0.24 s -> 0.07 s for 256 one-sample chunks).
    with zarr.config.set({"codec_pipeline.batch_size": 16, "async.concurrency": 64}):
        x = np.zeros((hi - lo, 0), np.uint8)
        if source == "raster":
            x = readers.read_rows(grp, "raster", lo, hi) if images else x
            s = np.concatenate([readers.read_rows(grp, "agent_state", lo, hi),
                                readers.read_rows(grp, "origin", lo, hi)[:, 2:3]], 1).astype(np.float32)
            return x, s, readers.read_rows(grp, "target", lo, hi)
        x = read_rows(grp, "layers", lo, hi) if images else x
    return x, read_rows(grp, "states", lo, hi), read_rows(grp, "target", lo, hi)


PREFETCH_REMOTE = 3  # shards read ahead per reader from an object store (docs/object-storage.md)


def per_rank(n: int, world: int, drop_last: bool = False) -> int:
    """Samples each rank yields an epoch, `DistributedSampler`'s rule: the n samples split evenly, the remainder
    padded by repeating the epoch's first samples (at most world - 1 of them), or with `drop_last` dropped."""
    return n // world if drop_last else -(-n // world)


def deal(n: int, rank: int, world: int, worker: int = 0, workers: int = 1, batch_size: int = 1,
         drop_last: bool = False) -> np.ndarray:
    """The positions in an epoch's sequence of n samples that one reader yields (wrapping round for the padding).

    Rank r takes the r-th of `world` equal contiguous blocks, so every rank yields the same number of samples and
    reads at most two shards in part. Within its block the DataLoader's workers take contiguous runs of whole
    batches: only the last worker can end on a short batch, so a DataLoader of `batch_size` yields exactly
    ceil(block / batch_size) batches (what its len() says), the same on every rank."""
    m = per_rank(n, world, drop_last)
    nb = -(-m // batch_size)
    b0, b1 = worker * nb // workers, (worker + 1) * nb // workers
    lo, hi = rank * m + min(b0 * batch_size, m), rank * m + min(b1 * batch_size, m)
    return np.arange(lo, hi, dtype=np.int64) % max(n, 1)


def epoch_sequence(rows: np.ndarray, shard_samples: int, seed: int, epoch: int, shuffle: bool) -> np.ndarray:
    """The epoch's rows in order: whole shards, permuted by (seed, epoch) when shuffling (the same permutation on
    every rank and worker: they deal it, never overlap), each shard's rows ascending."""
    shard = rows // shard_samples
    order = np.unique(shard)
    if shuffle:
        np.random.default_rng([seed, epoch]).shuffle(order)
    place = np.empty(int(order.max()) + 1 if len(order) else 0, np.int64)
    place[order] = np.arange(len(order))
    return rows[np.argsort(place[shard], kind="stable")]


def runs(rows: np.ndarray, per_read: int) -> list[np.ndarray]:
    """`rows` cut where a read's span of `per_read` rows (a shard, or a piece of one: `shards.per_read`) changes
    or the order goes back (the padding's wrap): each run is one read."""
    if len(rows) == 0:
        return []
    cut = np.flatnonzero((np.diff(rows // per_read) != 0) | (np.diff(rows) <= 0)) + 1
    return np.split(rows, cut)


def reader_index() -> tuple[int, int]:
    """(this DataLoader worker's index, workers in all); (0, 1) in the main process."""
    info = get_worker_info()
    return (0, 1) if info is None else (info.id, info.num_workers)


class Epochs:
    """The epoch an iteration of a stream deals: `set_epoch`'s, then one more at each further iteration by the
    same reader, so that a loop that never calls set_epoch (Lightning's, for an IterableDataset) still gets a
    new order every epoch, the same on every rank.

    Kept in shared memory, one counter per reader (the main process and each DataLoader worker): set_epoch
    reaches persistent workers, and a worker forked anew each epoch still knows how many iterations it began."""

    def __init__(self):
        from capsprep.pipeline.config import MAX_WORKERS

        self.t = torch.zeros(2 + MAX_WORKERS, dtype=torch.int64).share_memory_()  # [epoch, main, worker 0, ...]

    def set(self, epoch: int) -> None:
        self.t[1:] = 0
        self.t[0] = int(epoch)

    @property
    def current(self) -> int:
        """The epoch set last (what the main process's next iteration deals)."""
        return int(self.t[0] + self.t[1])

    def begin(self) -> int:
        """The epoch of the iteration that this reader begins now."""
        info = get_worker_info()
        slot = 1 if info is None else 2 + info.id % (len(self.t) - 2)
        epoch = int(self.t[0] + self.t[slot])
        self.t[slot] += 1
        return epoch


class ShardStream(IterableDataset):
    """Yields (row, layers uint8 [T,L,64,64], standardised states [T,5], target [F,2]) tuples (from a raster
    split: (row, image uint8 [3,H,W], [v, a, heading rate, yaw], target [F,2]), the state fed raw).

    Each epoch's sequence is the split's shards in a seeded permutation (`epoch_sequence`), dealt over ranks and
    then DataLoader workers (`deal`): every rank yields `len()` samples, every sample at least once over the ranks
    and exactly once in one process; the padding repeats at most world - 1 samples (none with `drop_last`, which
    drops them instead).

    :param buffer: shuffle-buffer size in samples (memory is bounded by it plus one shard);
        0 keeps the shard order within a worker.
    :param augment: [ours] transform each sample by a random rotation / mirror (`augment.py`),
        drawn from the seeded per-epoch generator, before standardising its states; a group name
        of `augment.GROUPS` ("d4", "rotations"), True for "d4", False for none.
    :param ranks: (rank, world size) of a distributed run.
    :param images: False reads no layers / images (each sample's is an empty [0] tensor): for a model
        that reads none, such as states only.
    :param batch_size: the DataLoader's batch size: workers are dealt whole batches (`loader` sets it).
    """

    def __init__(self, data: SplitData, seed: int = 0, buffer: int = 512, shuffle: bool = True,
                 rows: np.ndarray | None = None, augment: bool | str = False,
                 ranks: tuple[int, int] = (0, 1), images: bool = True, prefetch: int | None = None,
                 batch_size: int = 1, drop_last: bool = False):
        self.path, self.s = data.path, data.shard_samples
        # shards read ahead per reader, in a thread, so that a bucket's latency overlaps the compute: a few on
        # an object store, none from a local disk (the page cache reads ahead already)
        self.prefetch = (PREFETCH_REMOTE if location.is_remote(self.path) else 0) if prefetch is None else prefetch
        self.rows = np.asarray(data.rows if rows is None else rows)
        self.mean, self.std = data.stats_mean, data.stats_std
        if augment is True:
            augment = "d4"
        if augment and augment not in augment_module.GROUPS:
            raise CapsprepError(f"augmentation group must be one of {sorted(augment_module.GROUPS)}, got {augment!r}")
        self.seed, self.buffer, self.shuffle = seed, buffer, shuffle
        self.augment_group = augment or False
        self.augment = augment_module.GROUPS[augment] if augment else 0  # elements drawn from 0..augment-1
        self.source = data.source
        if augment and self.source != "render":
            raise CapsprepError("augmentation turns north-up chunks and global-axes states; the devkit's raster "
                                "is heading-up: train MTP / CoverNet with --no-augment")
        self.images = images
        self.layer_index = list(data.layer_index) if data.layer_index is not None else None
        self.centre = tuple(data.attrs["centre_px"]) if self.source == "render" else None
        self.shards = np.unique(self.rows // self.s)
        self.rank, self.world = ranks
        self.batch_size, self.drop_last = batch_size, drop_last
        self.epochs = Epochs()

    def set_epoch(self, epoch: int) -> None:
        self.epochs.set(epoch)

    @property
    def epoch(self) -> int:
        return self.epochs.current

    def __len__(self) -> int:
        """Samples this rank yields an epoch (every rank the same)."""
        return per_rank(len(self.rows), self.world, self.drop_last)

    def my_rows(self, epoch: int) -> np.ndarray:
        """The rows this reader yields at `epoch`, in the order it reads them (before the shuffle buffer)."""
        seq = epoch_sequence(self.rows, self.s, self.seed, epoch, self.shuffle)
        worker, workers = reader_index()
        return seq[deal(len(seq), self.rank, self.world, worker, workers, self.batch_size, self.drop_last)]

    def reader(self) -> int:
        """This reader's index over every rank's DataLoader workers (rank-major): what its generators are seeded by."""
        worker, workers = reader_index()
        return self.rank * workers + worker

    def __iter__(self):
        epoch = self.epochs.begin()
        yield from self.samples(self.my_rows(epoch), (self.seed, epoch, self.reader()))

    def samples(self, rows: np.ndarray, key: tuple):
        """The samples of `rows` (read run by run, each run in one read), augmented and shuffled by generators
        seeded with `key` + a purpose."""
        grp = readers.open_at(self.path)  # opened per worker: handles do not cross forks
        rng = np.random.default_rng([*key, 1])
        aug_rng = np.random.default_rng([*key, 2])
        per = shards.per_read(grp["layers" if self.source == "render" else "raster"], self.s) if self.images else self.s
        parts = runs(rows, per)
        spans = [(int(r[0]), int(r[-1]) + 1) for r in parts]
        buf: list = []
        for run, (lo, _), (L, S, Y) in zip(parts, spans, _read_ahead(grp, self.source, spans, self.images,
                                                                      self.prefetch)):
            if self.layer_index is not None and self.images:
                L = L[:, :, self.layer_index]  # the model's layers, in its order
            for k in run - lo:
                lk, sk, yk = L[k], S[k], Y[k]
                if self.augment:  # the same draws with or without images: a states-only run is the same run
                    g = int(aug_rng.integers(self.augment))
                    if self.images:
                        lk, sk, yk = augment_module.apply(g, lk, sk, yk, self.centre)
                    else:
                        _, sk, yk = augment_module.apply(g, np.zeros((1, 1, 2, 2), np.uint8), sk, yk)
                sk = ((sk - self.mean) / self.std).astype(np.float32)
                if not self.shuffle or self.buffer <= 0:
                    yield lo + int(k), torch.from_numpy(lk), torch.from_numpy(sk), torch.from_numpy(yk)
                    continue
                # a buffered sample owns its pixels: a view would keep its whole shard (~26 MB) alive for as
                # long as any one of its samples waits in the buffer, dozens of shards at once
                item = (lo + int(k), torch.from_numpy(lk.copy()), torch.from_numpy(sk), torch.from_numpy(yk.copy()))
                if len(buf) < self.buffer:
                    buf.append(item)
                else:
                    j = int(rng.integers(len(buf)))
                    buf[j], item = item, buf[j]
                    yield item
        if buf:
            for j in rng.permutation(len(buf)):
                yield buf[j]


def _read_ahead(grp, source: str, spans: list, images: bool, depth: int):
    """read_inputs of each span in order, up to `depth` of them read ahead in a thread (0: read on demand)."""
    if depth <= 0:
        for lo, hi in spans:
            yield read_inputs(grp, source, lo, hi, images)
        return
    from collections import deque
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(1) as pool:
        ahead: deque = deque()
        for lo, hi in spans:
            ahead.append(pool.submit(read_inputs, grp, source, lo, hi, images))
            if len(ahead) > depth:
                yield ahead.popleft().result()
        while ahead:
            yield ahead.popleft().result()


def collate(batch):
    """(rows, layers, states, target) tensors of a list of samples. numpy stacks them: 2.2x torch.stack on uint8
    layers (0.35 against 0.79 ms for 32 samples). Stacking into shared memory in a DataLoader worker, as torch's
    default_collate does, was slower here (a new segment per batch: 2.6-2.7k against 2.9-3.2k samples/s on 2
    workers). In a worker they cross to the main process by value, the layers bit-packed (`transfer.for_main`)."""
    rows, layers, states, target = zip(*batch)
    layers, states, target = (torch.from_numpy(np.stack([t.numpy() for t in p])) for p in (layers, states, target))
    return (transfer.for_main(torch.tensor(rows)), transfer.for_main(layers, pixels=True), transfer.for_main(states),
            transfer.for_main(target))


def loader(stream: ShardStream, batch_size: int, workers: int = 0, pin_memory: bool = False):
    """Batches of the stream, its workers dealt whole batches; no more DataLoader workers than this rank has shards
    (a worker without one idles). `pin_memory`: batches in page-locked memory, for non-blocking copies to a GPU."""
    workers = min(workers, max(1, -(-len(stream.shards) // stream.world))) if workers else 0
    stream.batch_size = batch_size
    return torch.utils.data.DataLoader(stream, batch_size=batch_size, num_workers=workers, collate_fn=collate,
                                       persistent_workers=False, pin_memory=pin_memory)
