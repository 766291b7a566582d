"""`capstrain fit` under torch.distributed: 2 CPU processes with gloo, as torchrun would start them."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from capsprep.pipeline.errors import CapsprepError
from capsprep.train.config import PROFILES, ModelConfig
from capsprep.train.data.stream import ShardStream, collate, load_split, loader
from capsprep.train.engine import checkpoint
from capsprep.train.engine.distributed import World, local_batch, wrap
from capsprep.train.engine.epoch import batch_loss
from capsprep.train.engine.fit import fit
from capsprep.train.models.registry import get_model

# The paper's network without batch statistics (z_norm none): one DDP step equals one process's step.
CFG = dataclasses.replace(PROFILES["quick"], epochs=2, batch_size=8, max_train_samples=48, max_val_samples=16,
                          milestones=(1,),
                          augment=False, model=ModelConfig(maps_of="last"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _spawn(fn, *args, world: int = 2) -> None:
    """Run fn(rank, world, *args) in `world` fresh processes joined by gloo (torchrun's environment)."""
    port = _free_port()
    torch.multiprocessing.spawn(_entry, args=(world, port, fn, args), nprocs=world, join=True)


def _entry(rank: int, world: int, port: int, fn, args) -> None:
    os.environ.update({"RANK": str(rank), "WORLD_SIZE": str(world), "LOCAL_RANK": str(rank),
                       "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)})
    torch.set_num_threads(1)
    fn(rank, world, *args)


def _deal(rank: int, world: int, out: str, path: str) -> None:
    import torch.distributed as dist

    from capsprep.train.engine.distributed import gather, setup, teardown

    w = setup()
    data = load_split(Path(out), "val")  # 8 shards of 64 for 2 ranks x 2 workers: 2 shards a reader
    rows = []
    for epoch in (0, 1):
        stream = ShardStream(data, seed=5, buffer=64, ranks=(w.rank, w.size))
        stream.set_epoch(epoch)
        mine = np.array([int(r) for b, *_ in loader(stream, 16, workers=2) for r in b])
        rows.append(gather(w, mine)[0])
    dist.barrier()
    if w.main:
        np.save(path, np.stack(rows))
    teardown()


def _padded_once(rows: np.ndarray, want: np.ndarray, world: int) -> None:
    """Every sample of `want` at least once; the padding (DistributedSampler's) repeats fewer than `world`."""
    assert np.array_equal(np.unique(rows), want) and len(rows) - len(want) < world


def test_every_rank_gets_the_same_samples_and_together_every_sample(stores):
    # The deal is a pure function of (rank, world size, DataLoader worker, epoch): each rank's stream
    # is built here as its process builds it (the gloo version below runs the two processes).
    data = load_split(stores, "val")
    epochs = []
    for epoch in (0, 1):
        seen = []
        for rank in (0, 1):
            stream = ShardStream(data, seed=5, buffer=64, ranks=(rank, 2))
            stream.set_epoch(epoch)
            seen.append([int(r) for b, *_ in loader(stream, 16, workers=2) for r in b])
            assert len(seen[-1]) == len(stream) == -(-len(data.rows) // 2)
        epochs.append(np.concatenate(seen))
    for rows in epochs:
        _padded_once(rows, data.rows, 2)
    assert not np.array_equal(epochs[0], epochs[1])  # a new deal (and shuffle) each epoch


def test_ranks_share_a_single_shard_and_their_gathered_predictions_are_one_processs(stores):
    from capsprep.train.engine.inference import predict, predict_modes

    data = load_split(stores, "val")
    one = data.rows[data.rows < data.shard_samples][:-1]  # the first shard only, an odd number of rows
    model = _model(data, ShardStream(data, shuffle=False, rows=one)).eval()
    parts = [predict(model, ShardStream(data, shuffle=False, buffer=0, rows=one, ranks=(r, 2)), 16) for r in (0, 1)]
    assert len(parts[0][0]) == len(parts[1][0]) == -(-len(one) // 2)  # each reads its part of the shard
    rows, pred = (np.concatenate(x) for x in zip(*parts))  # what gather does with the ranks' shares
    rows, first = np.unique(rows, return_index=True)  # what validation does with the padding
    alone = predict(model, ShardStream(data, shuffle=False, buffer=0, rows=one), 16)
    assert np.array_equal(rows, one) and np.allclose(pred[first], alone[1], atol=1e-5)
    none = ShardStream(data, shuffle=False, rows=one[:1], ranks=(1, 2), drop_last=True)  # 1 row over 2: dropped
    *_, best = predict_modes(model, none, 16, min_ade=True)
    assert best.shape == (0,)


def _fit_one_shard(rank: int, world: int, out: str, run_dir: str) -> None:
    cfg = dataclasses.replace(CFG, epochs=1, train_split="train_val", val_split="holdout", max_train_samples=None,
                              max_val_samples=None)
    fit(Path(out), Path(run_dir), cfg, progress=False)


@pytest.mark.slow
def test_two_ranks_train_and_validate_on_a_split_of_one_shard(stores, synth_root, tmp_path):
    from capsprep.pipeline.config import RenderConfig
    from capsprep.pipeline.stages.render import run_render

    out = tmp_path / "out"
    shutil.copytree(stores / "states", out / "states")
    run_render(synth_root, out, "train_val", RenderConfig(shard_samples=256), progress=False)  # 230: one shard
    run = tmp_path / "run"
    _spawn(_fit_one_shard, str(out), str(run))  # rank 1 is dealt no shard of train nor of the holdout
    rec = json.loads((run / "metrics.jsonl").read_text().splitlines()[0])
    assert rec["world_size"] == 2 and rec["train_samples"] > 0 and np.isfinite(rec["val_ade"]).all()
    assert (run / "best.pt").is_file()


@pytest.mark.slow
def test_the_same_deal_gathered_over_two_gloo_processes(stores, tmp_path):
    path = tmp_path / "rows.npy"
    _spawn(_deal, str(stores), str(path))
    rows = np.load(path)
    want = load_split(stores, "val").rows
    for epoch_rows in rows:
        _padded_once(epoch_rows, want, 2)
    assert not np.array_equal(rows[0], rows[1])  # a new deal (and shuffle) each epoch


def _batch(out: Path, n: int = 8):
    data = load_split(out, "train")
    stream = ShardStream(data, shuffle=False, buffer=0, rows=data.rows[:n])
    items = list(stream)
    return data, stream, items


def _model(data, stream):
    torch.manual_seed(0)
    model = get_model(CFG.model)
    model.set_standardisation(stream.mean, stream.std, centre=stream.centre)
    return model


def _one_step(rank: int, world: int, out: str, path: str) -> None:
    from capsprep.train.engine.distributed import setup, teardown

    w = setup()
    data, stream, items = _batch(Path(out))
    model = _model(data, stream)
    opt = torch.optim.SGD(model.parameters(), lr=0.1)  # see below
    step = wrap(model, lambda m, x, s, y: batch_loss(m, x, s, y, CFG), w)
    n = local_batch(len(items), w)
    _, x, s, y = collate(items[w.rank * n:(w.rank + 1) * n])  # this rank's half of the global batch
    model.train()
    loss = step(x.float() / 255.0, s, y)
    opt.zero_grad()
    loss.backward()
    grads = {k: p.grad.clone() for k, p in model.named_parameters() if p.grad is not None}
    opt.step()
    if w.main:
        torch.save({"weights": model.state_dict(), "grads": grads}, path)
    teardown()


@pytest.mark.slow  # two torchrun processes; the exactly-once deal over ranks is in make test
def test_one_step_on_two_processes_equals_one_step_on_one(stores, tmp_path):
    path = tmp_path / "ddp.pt"
    _spawn(_one_step, str(stores), str(path))
    data, stream, items = _batch(stores)
    model = _model(data, stream)
    # SGD: a step is lr x the gradient, so equal gradients mean equal weights. (Adam's first step is
    # lr x g / |g|: a component with g ~ 1e-8 turns a rounding difference into a different step.)
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    step = wrap(model, lambda m, x, s, y: batch_loss(m, x, s, y, CFG), World())
    _, x, s, y = collate(items)
    model.train()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    loss = step(x.float() / 255.0, s, y)
    opt.zero_grad()
    loss.backward()
    grads = {k: p.grad for k, p in model.named_parameters() if p.grad is not None}
    opt.step()
    ddp = torch.load(path)
    assert ddp["grads"].keys() == grads.keys() and len(grads) > 10
    for k, g in grads.items():  # the averaged gradient is the whole batch's, up to summation order
        torch.testing.assert_close(ddp["grads"][k], g, rtol=1e-4, atol=1e-7)
    moved = 0
    for k, v in model.state_dict().items():
        torch.testing.assert_close(ddp["weights"][k], v, rtol=1e-5, atol=1e-6)
        moved += int(not torch.equal(v, before[k]))
    assert moved > 10  # the step did move the weights (the comparison is not of two untouched models)


def test_a_global_batch_that_does_not_split_is_one_clear_line():
    with pytest.raises(CapsprepError, match="batch size 9 does not split over 2 processes"):
        local_batch(9, World(0, 2))


def _fit_one_epoch(rank: int, world: int, out: str, run_dir: str) -> None:
    fit(Path(out), Path(run_dir), CFG, progress=False, stop_after=1)


@pytest.mark.slow
def test_a_two_process_run_resumes_on_one_process(stores, tmp_path):
    run = tmp_path / "run"
    _spawn(_fit_one_epoch, str(stores), str(run))
    first = checkpoint.load(run / "last.pt")
    assert first["epoch"] == 1 and first["world_size"] == 2
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in lines] == [1] and lines[0]["world_size"] == 2
    assert lines[0]["train_samples"] == CFG.max_train_samples  # both ranks' samples, counted once
    res = fit(stores, run, CFG, resume=True, progress=False)  # world size 1 now
    assert [r["epoch"] for r in res["history"]] == [2]
    last = checkpoint.load(run / "last.pt")
    assert last["epoch"] == 2 and last["world_size"] == 1
    assert any(not torch.equal(last["model"][k], first["model"][k]) for k in first["model"])
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in lines] == [1, 2]


@pytest.mark.slow
def test_torchrun_runs_capstrain_fit_with_no_other_flag(stores, tmp_path):
    torchrun = Path(sys.executable).with_name("torchrun")
    capstrain = Path(sys.executable).with_name("capstrain")
    run = tmp_path / "run"
    r = subprocess.run([str(torchrun), "--nproc-per-node", "2", "--master-port", str(_free_port()), str(capstrain),
                        "fit", "--out", str(stores), "--run-dir", str(run), "--epochs", "1", "--batch-size", "8",
                        "--max-train-samples", "48", "--no-augment"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.count("fit: best val ADE@6s") == 1  # rank 0 alone reports
    rec = json.loads((run / "metrics.jsonl").read_text().splitlines()[0])
    assert rec["world_size"] == 2 and rec["train_samples"] == 48
    assert (run / "best.pt").is_file() and not list(run.glob("*.rank*"))
