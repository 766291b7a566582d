"""A stage's shard tasks on a Dask cluster (dask.distributed) instead of forked local workers.

`--scheduler tcp://host:8786` connects to a running scheduler (`dask scheduler`, with `dask worker
tcp://host:8786` on each machine); `--scheduler local:N` starts a LocalCluster of N one-thread
worker processes here. The tasks are the ones `--workers` runs, and so is the commit protocol
(`shards.py`): a task writes its shard into a private temporary array, renames it in and then its
marker. A task lost with its worker is resubmitted by the scheduler and, being deterministic,
rewrites the same bytes: a shard is never duplicated, and a shard committed stays committed. The
workers must see the output folder at the same path (a shared filesystem).
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable, Iterator

from capsprep.pipeline.config import MAX_WORKERS
from capsprep.pipeline.errors import CapsprepError

TIMEOUT_S = 10.0  # how long a --scheduler may take to answer


def parse(scheduler: str) -> tuple[str, str | int]:
    """("local", N) or ("address", "tcp://host:port")."""
    if scheduler.startswith("local:"):
        try:
            n = int(scheduler.split(":", 1)[1])
        except ValueError:
            n = 0
        if not 1 <= n <= MAX_WORKERS:
            raise CapsprepError(f"--scheduler {scheduler!r}: local:N needs 1 <= N <= {MAX_WORKERS} workers")
        return "local", n
    if "://" not in scheduler:
        raise CapsprepError(f"--scheduler {scheduler!r}: give a scheduler address (tcp://host:8786) or local:N")
    return "address", scheduler


@contextlib.contextmanager
def client_for(scheduler: str, timeout_s: float = TIMEOUT_S, tasks: int | None = None) -> Iterator:
    """A dask.distributed Client for `scheduler`; a scheduler that does not answer is one line. A local
    cluster starts no more workers than there are `tasks`."""
    from distributed import Client, LocalCluster

    kind, where = parse(scheduler)
    if kind == "local" and tasks is not None:
        where = max(1, min(int(where), tasks))
    cluster = None
    try:
        if kind == "local":
            cluster = LocalCluster(n_workers=int(where), threads_per_worker=1, processes=True,
                                   dashboard_address=None, silence_logs=logging.ERROR)
            client = Client(cluster)
        else:
            client = Client(where, timeout=f"{timeout_s}s")
    except (OSError, TimeoutError) as e:
        if cluster is not None:
            cluster.close()
        raise CapsprepError(f"no Dask scheduler answers at {scheduler} within {timeout_s:g} s "
                            f"({type(e).__name__}): start one (`dask scheduler`) or use --scheduler local:N") from None
    try:
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def runner(scheduler: str, timeout_s: float, desc: str, key_prefix: str, progress: bool, size: Callable) -> Callable:
    """A shard stage's `Plan.runner`: its tasks on the Dask cluster at `scheduler`, each keyed by `key_prefix`
    and its shard (`task.shard`), so that a rerun's tasks are the same tasks."""
    def run(worker, tasks, total):
        with client_for(scheduler, timeout_s, len(tasks)) as client:
            return run_tasks(client, worker, tasks, desc, progress, total, size,
                             key=lambda t: f"{key_prefix}-{t.shard}")
    return run


def run_tasks(client, fn: Callable, tasks: list, desc: str, progress: bool, total: int, size: Callable,
              key: Callable) -> list:
    """fn over tasks on the cluster, one progress bar of `total` samples. `key(task)` names each task
    (the same name for the same shard: the scheduler then never runs two of it at once)."""
    from distributed import as_completed
    from distributed.scheduler import KilledWorker

    from capsprep.pipeline.progress import bar as progress_bar

    futures = [client.submit(fn, t, key=key(t), pure=False) for t in tasks]
    results = []
    with progress_bar(total, desc, "sample", progress) as bar:
        try:
            for fut in as_completed(futures):
                try:
                    res = fut.result()  # a task's CapsprepError comes back as itself: one line
                except KilledWorker as e:
                    raise CapsprepError(f"{desc}: task {fut.key} lost its worker too often ({e}); committed "
                                        f"shards are kept: rerun to continue") from None
                bar.update(size(res))
                results.append(res)
        finally:
            client.cancel([f for f in futures if not f.done()])
    return results
