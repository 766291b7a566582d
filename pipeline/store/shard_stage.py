"""The engine of the stages that write a sharded store (render; the devkit's input representation).

One lifecycle for both: is the final store up to date → open (or resume) the partial store → the
shards not committed yet → compute them (forked workers, or a Dask cluster) → mark the store
complete, write its Parquet index → swap both in. A stage says only what its store holds
(`create`), what one shard's task is and how it is computed (`task`, `worker`), and what its index
rows are (`index`): `render.py` and `input_representation.py`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import zarr

from capsprep.pipeline.store import layout, parquet, shards


@dataclass
class ShardStage:
    kind: str  # "render" | "raster": the store's name in OUT's layout, and the command that redoes it
    out: Path
    split: str
    inputs_hash: str

    @property
    def final(self) -> Path:
        return layout.store(self.out, self.kind, self.split)

    @property
    def partial(self) -> Path:
        return layout.store_partial(self.out, self.kind, self.split)

    @property
    def index(self) -> Path:
        return layout.store_index(self.out, self.kind, self.split)

    @property
    def pending_index(self) -> Path:
        return layout.store_index_pending(self.out, self.kind, self.split)

    def up_to_date(self, overwrite: bool) -> bool:
        """True when the final store is complete and made from these inputs; raises when it is another's."""
        return shards.check_final(self.final, self.index, self.pending_index, self.inputs_hash, overwrite)


@dataclass
class Plan:
    """What a stage computes: n rows in shards of `shard_samples`."""

    n: int
    shard_samples: int
    create: Callable[[Path], None]  # makes the empty partial store
    task: Callable[[int, int, int, Path], tuple]  # (shard, lo, hi, partial) -> the worker's argument
    worker: Callable[[tuple], object]  # computes and commits one shard (picklable: forked or sent)
    size: Callable[[object], int]  # samples in a worker's result (for the progress bar)
    index: Callable[[zarr.Group], tuple[dict, dict]]  # the finished store -> (index columns, index metadata)
    runner: Callable | None = None  # (worker, tasks, total) -> results; default: forked workers


def run(stage: ShardStage, plan: Plan, workers: int = 1, progress: bool = True, overwrite: bool = False,
        limit_shards: int | None = None) -> dict:
    """Compute the shards not yet committed and, once all are, swap the store and its index in.
    Returns {"complete", "path", "results"} (+ "bytes" when complete); `limit_shards` stops early."""
    shards.open_partial(stage.partial, stage.inputs_hash, overwrite, plan.create)
    s = plan.shard_samples
    n_shards = (plan.n + s - 1) // s
    done = shards.committed(stage.partial, n_shards)
    todo = [i for i in range(n_shards) if i not in done][:limit_shards]
    tasks = [plan.task(i, i * s, min(plan.n, (i + 1) * s), stage.partial) for i in todo]
    total = sum(min(plan.n, (i + 1) * s) - i * s for i in todo)
    if plan.runner is None:
        results = shards.run_tasks(plan.worker, tasks, workers, f"{stage.kind} {stage.split}", progress, total,
                                   plan.size)
    else:
        results = plan.runner(plan.worker, tasks, total)
    if len(shards.committed(stage.partial, n_shards)) < n_shards:
        return {"complete": False, "path": stage.partial, "results": results}
    grp = zarr.open_group(stage.partial, mode="r+")
    grp.attrs.update({"complete": True})
    columns, meta = plan.index(grp)
    parquet.write_table(stage.pending_index, "render_index", {}, columns, {**meta, "inputs_hash": stage.inputs_hash})
    shards.swap_in(stage.partial, stage.final, stage.pending_index, stage.index)
    return {"complete": True, "path": stage.final, "results": results, "bytes": shards.du(stage.final)}
