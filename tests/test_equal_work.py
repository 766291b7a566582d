"""DistributedSampler's contract, kept by our stores' Dataset and by the trainer's stream (one deal for both):
every rank yields the same samples and batches an epoch, `len()` is per rank and `len(DataLoader)` is what a
rank yields, every epoch has a new order that reaches persistent workers, and a DDP loop cannot hang."""

from __future__ import annotations

import os
import socket
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from torch.utils.data import DataLoader

from capsprep import StoreDataset
from capsprep.train.data.stream import deal, epoch_sequence, load_split, per_rank, runs


@given(n=st.integers(0, 400), world=st.integers(1, 8), workers=st.integers(1, 4), batch=st.integers(1, 40),
       drop_last=st.booleans())
def test_the_deal_gives_every_rank_the_same_count_and_covers_every_sample(n, world, workers, batch, drop_last):
    per = [[deal(n, r, world, w, workers, batch, drop_last) for w in range(workers)] for r in range(world)]
    m = per_rank(n, world, drop_last)
    for rank in per:
        assert sum(len(p) for p in rank) == m
        # whole batches to every worker but the last one with any: the DataLoader yields ceil(m / batch)
        assert sum(-(-len(p) // batch) for p in rank) == -(-m // batch)
    got = Counter(int(i) for rank in per for p in rank for i in p)
    if drop_last:
        assert max(got.values(), default=1) == 1 and len(got) == world * (n // world)
    else:
        assert set(got) == set(range(n)) and got.total() - n < world  # the padding repeats < world samples


def test_the_sequence_is_whole_shards_in_a_seeded_order_and_a_run_is_one_read():
    rows = np.array([0, 1, 3, 4, 5, 8, 9, 10, 11])  # shards of 4: [0 1 3] [4 5] [8 9 10 11]
    seq = epoch_sequence(rows, 4, seed=1, epoch=0, shuffle=True)
    assert sorted(seq.tolist()) == rows.tolist()
    assert [list(r) for r in runs(seq, 4)] == [list(rows[rows // 4 == s]) for s in dict.fromkeys(seq // 4)]
    assert np.array_equal(seq, epoch_sequence(rows, 4, seed=1, epoch=0, shuffle=True))
    orders = {tuple(dict.fromkeys(epoch_sequence(rows, 4, 1, e, True) // 4)) for e in range(6)}
    assert len(orders) > 1  # another epoch, another order of the shards
    assert [list(r) for r in runs(np.array([8, 9, 0, 1]), 4)] == [[8, 9], [0, 1]]  # the padding's wrap: new read


def _per_rank(ds_of, world: int, batch: int, workers: int = 2):
    """For each rank: (its batches' sizes, its rows, len(DataLoader))."""
    out = []
    for rank in range(world):
        dl = DataLoader(ds_of(rank), batch_size=batch, num_workers=workers, collate_fn=StoreDataset.collate)
        rows = [b.rows.tolist() for b in dl]
        out.append(([len(r) for r in rows], [i for r in rows for i in r], len(dl)))
    return out


@pytest.mark.parametrize("world", [2, pytest.param(3, marks=pytest.mark.slow), 4])
def test_every_rank_yields_as_many_batches_as_its_dataloader_says(stores, world):
    # val: 490 samples in 8 shards of 64. Dealt by whole shards, world 4 left a rank with none.
    want = load_split(stores, "val").rows

    def ds_of(rank):
        return StoreDataset(stores, "val", fields=("target",), seed=3, ranks=(rank, world), batch_size=16)

    ranks = _per_rank(ds_of, world, 16)
    assert len({tuple(sizes) for sizes, _, _ in ranks}) == 1  # the same batches on every rank
    for sizes, rows, length in ranks:
        assert len(sizes) == length == -(-per_rank(len(want), world) // 16) and len(rows) == len(ds_of(0))
    seen = Counter(i for _, rows, _ in ranks for i in rows)
    assert set(seen) == set(want.tolist()) and seen.total() - len(want) < world
    dropped = _per_rank(lambda r: StoreDataset(stores, "val", fields=("target",), ranks=(r, world), batch_size=16,
                                               drop_last=True), world, 16)
    assert Counter(i for _, rows, _ in dropped for i in rows).most_common(1)[0][1] == 1  # drop_last: no repeat
    assert {len(rows) for _, rows, _ in dropped} == {len(want) // world}


def _orders(stores, persistent: bool, set_epoch: bool) -> list[list[int]]:
    ds = StoreDataset(stores, "val", fields=("target",), seed=3, batch_size=32)
    dl = DataLoader(ds, batch_size=32, num_workers=2, persistent_workers=persistent, collate_fn=StoreDataset.collate)
    orders = []
    for epoch in range(3):
        if set_epoch:
            ds.set_epoch(epoch)
        orders.append([i for b in dl for i in b.rows.tolist()])
    return orders


@pytest.mark.parametrize("persistent", [True, pytest.param(False, marks=pytest.mark.slow)])
def test_each_epoch_is_a_new_order_with_or_without_set_epoch_and_the_same_on_a_rerun(stores, persistent):
    want = sorted(load_split(stores, "val").rows.tolist())
    told = _orders(stores, persistent, set_epoch=True)
    assert all(sorted(o) == want for o in told)
    assert len({tuple(o) for o in told}) == 3  # set_epoch reaches the (persistent) workers
    assert _orders(stores, persistent, set_epoch=True) == told  # deterministic
    untold = _orders(stores, persistent, set_epoch=False)  # Lightning's loop: iterating again is the next epoch
    assert untold == told


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_loop(rank: int, world: int, port: int, out: str, splits: list[str], result: str) -> None:
    """A plain-torch DDP loop as a user writes it: StoreDataset, a DataLoader with 2 workers, one all-reduce a
    step; two epochs of each split in turn, in one process group (one start-up for both)."""
    import torch.distributed as dist

    os.environ.update({"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)})
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=world, timeout=__import__("datetime").timedelta(seconds=60))
    record = {}
    for split in splits:
        ds = StoreDataset(Path(out), split, fields=("target",), batch_size=16)  # ranks from the process group
        dl = DataLoader(ds, batch_size=16, num_workers=2, collate_fn=StoreDataset.collate)
        steps = []
        for epoch in range(2):
            ds.set_epoch(epoch)
            n = 0
            for b in dl:
                t = b.target.sum().reshape(1)
                dist.all_reduce(t)  # a rank with no batch left would leave the others waiting here
                n += 1
            steps.append(n)
        record[split] = {"steps": steps, "len": len(dl)}
    torch.save(record, f"{result}.{rank}")
    dist.barrier()
    dist.destroy_process_group()


@pytest.fixture(scope="module")
def uneven(stores, synth_root, tmp_path_factory):
    """train_val in one shard (230 samples), val in 4 uneven ones (490: 128 x 3 + 106)."""
    import shutil

    from capsprep.pipeline.config import RenderConfig
    from capsprep.pipeline.stages.render import run_render

    out = tmp_path_factory.mktemp("uneven")
    shutil.copytree(stores / "states", out / "states")
    run_render(synth_root, out, "train_val", RenderConfig(shard_samples=256), progress=False)
    run_render(synth_root, out, "val", RenderConfig(shard_samples=128), progress=False)
    return out


@pytest.mark.slow
@pytest.mark.parametrize("world", [2, 3])
def test_a_real_ddp_loop_over_one_shard_and_over_uneven_shards_finishes_with_equal_steps(uneven, tmp_path, world):
    import subprocess
    import sys

    splits = ["train_val", "val"]
    result = tmp_path / "steps.pt"
    code = (f"import torch.multiprocessing as mp, tests.test_equal_work as t\n"
            f"mp.spawn(t._ddp_loop, args=({world}, {_free_port()}, {str(uneven)!r}, {splits!r}, {str(result)!r}), "
            f"nprocs={world}, join=True)\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).parents[1], capture_output=True,
                       text=True, timeout=240)  # a hang would be a timeout, not a pass
    assert r.returncode == 0, r.stderr[-2000:]
    recs = [torch.load(f"{result}.{k}", weights_only=True) for k in range(world)]
    for split in splits:
        assert len({tuple(rec[split]["steps"]) for rec in recs}) == 1  # equal steps on every rank, every epoch
        assert recs[0][split]["steps"] == [recs[0][split]["len"]] * 2 and recs[0][split]["len"] > 0, split
