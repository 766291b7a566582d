"""The engine of the stages that write a sharded store (render; the devkit's input representation).

One lifecycle for both: is the final store up to date → open (or resume) the partial store → the
shards not committed yet → compute them (forked workers, or a Dask cluster) → mark the store
complete, write its Parquet index → swap both in. A stage says only what its store holds
(`create`), what one shard's task is and how it is computed (`task`, `worker`), and what its index
rows are (`index`): `render.py` and `input_representation.py`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import zarr

from capsprep.pipeline.store import layout, location, parquet, repository, shards
from capsprep.pipeline.store.commit import LocalCommit, LocalPartial, Partial, RepoCommit, StoreCommit


@dataclass
class ShardStage:
    kind: str  # "render" | "raster": the store's name in OUT's layout, and the command that redoes it
    out: Path | str  # a folder, or an object store's URL
    split: str
    inputs_hash: str
    config: dict | None = None  # the stage's options, named when a store made with others is refused
    commit: StoreCommit = field(init=False)  # how the store becomes visible there (`commit.py`)

    def __post_init__(self):
        if location.is_remote(self.out):
            self.commit = RepoCommit(str(self.final), str(layout.store_index(self.out, self.kind, self.split)))
        else:
            self.commit = LocalCommit(Path(self.final), Path(self.partial), Path(self.index), Path(self.pending_index))

    @property
    def final(self):
        return layout.store(self.out, self.kind, self.split)

    @property
    def partial(self):
        return layout.store_partial(self.out, self.kind, self.split)

    @property
    def index(self):
        return layout.store_index(self.out, self.kind, self.split)

    @property
    def pending_index(self):
        return layout.store_index_pending(self.out, self.kind, self.split)

    def up_to_date(self, overwrite: bool) -> bool:
        """True when the final store is complete and made from these inputs; raises when it is another's."""
        return self.commit.up_to_date(self.inputs_hash, overwrite, self.config)


@dataclass
class Plan:
    """What a stage computes: n rows in shards of `shard_samples`."""

    n: int
    shard_samples: int
    create: Callable[[Path], None]  # makes the empty partial store
    task: Callable[[int, int, int, Partial], tuple]  # (shard, lo, hi, partial) -> the worker's argument
    worker: Callable[[tuple], object]  # computes and commits one shard (picklable: forked or sent)
    size: Callable[[object], int]  # samples in a worker's result (for the progress bar)
    index: Callable[[zarr.Group], tuple[dict, dict]]  # the finished store -> (index columns, index metadata)
    runner: Callable | None = None  # (worker, tasks, total) -> results; default: forked workers


def run(stage: ShardStage, plan: Plan, workers: int = 1, progress: bool = True, overwrite: bool = False,
        limit_shards: int | None = None) -> dict:
    """Compute the shards not yet committed and, once all are, swap the store and its index in.
    Returns {"complete", "path", "results"} (+ "bytes" when complete); `limit_shards` stops early."""
    partial = stage.commit.open(stage.inputs_hash, overwrite, plan.create)
    s = plan.shard_samples
    n_shards = (plan.n + s - 1) // s
    done = partial.committed(n_shards)
    todo = [i for i in range(n_shards) if i not in done][:limit_shards]
    tasks = [plan.task(i, i * s, min(plan.n, (i + 1) * s), partial) for i in todo]
    total = sum(min(plan.n, (i + 1) * s) - i * s for i in todo)
    if plan.runner is None:
        results = shards.run_tasks(plan.worker, tasks, workers, f"{stage.kind} {stage.split}", progress, total,
                                   plan.size)
    else:
        results = plan.runner(plan.worker, tasks, total)
    if len(partial.committed(n_shards)) < n_shards:
        return {"complete": False, "path": stage.partial if isinstance(partial, LocalPartial) else partial.url,
                "results": results}
    grp = partial.group("r+")
    grp.attrs.update({"complete": True})
    columns, meta = plan.index(grp)
    final = stage.commit.publish(partial, lambda path: parquet.write_table(
        path, "render_index", {}, columns, {**meta, "inputs_hash": stage.inputs_hash}))
    return {"complete": True, "path": stage.final, "results": results, "bytes": store_bytes(final)}


def store_bytes(store) -> int:
    """Bytes of a published store: its folder, or on an object store its published version's chunks."""
    if not location.is_remote(store):
        return shards.du(Path(store))
    grp = repository.open_pinned(repository.published(str(store)))
    return sum(int(grp[name].nbytes_stored()) for name in grp.array_keys())
