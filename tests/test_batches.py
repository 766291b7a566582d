"""The public loader (`capsprep.batches`, `capsprep.StoreDataset`): named fields, only the chosen arrays read,
the README's examples run as written, and the public API is what the README uses."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import zarr

from capsprep import StoreDataset, batches
from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.layers import DEFAULT
from capsprep.pipeline.store import shards
from capsprep.pipeline.store.shards import rows_per_read
from capsprep.train.data import stream as stream_module
from capsprep.train.data.stream import ShardStream, load_split

README = Path(__file__).resolve().parents[1] / "README.md"
TRAINING = README.parent / "docs" / "training.md"  # the Lightning example, beside the trainer's docs


def test_a_batch_has_the_named_fields_with_their_documented_shapes(stores):
    b = next(iter(batches(stores, "train", batch_size=8)))
    assert b.layers.shape == (8, 5, len(DEFAULT), 64, 64) and b.layers.dtype == torch.uint8  # the default layers
    assert b.states.shape == (8, 5, 5) and b.states.dtype == torch.float32
    assert b.target.shape == (8, 12, 2) and b.rows.shape == (8,)
    assert b.raster is None


def test_without_layers_no_pixel_is_read_and_the_rest_is_the_same_stream(stores):
    with_maps = list(batches(stores, "val", batch_size=16, shuffle=True, seed=4))
    without = list(batches(stores, "val", fields=("states", "target"), batch_size=16, shuffle=True, seed=4))
    assert all(b.layers is None for b in without)
    for a, b in zip(with_maps, without, strict=True):
        assert torch.equal(a.rows, b.rows) and torch.equal(a.states, b.states) and torch.equal(a.target, b.target)


def test_a_states_only_stream_with_augmentation_draws_the_same_transforms(stores):
    data = load_split(stores, "train")
    a = [(r, s, y) for r, _, s, y in ShardStream(data, seed=1, augment="d4")]
    items = list(ShardStream(data, seed=1, augment="d4", images=False))
    assert all(px.numel() == 0 for _, px, _, _ in items)
    b = [(r, s, y) for r, _, s, y in items]
    assert len(a) == len(b) == len(data.rows)
    for (ra, sa, ya), (rb, sb, yb) in zip(a, b):
        assert ra == rb and torch.equal(sa, sb) and torch.equal(ya, yb)


def test_each_row_once_per_epoch_and_the_epoch_reshuffles(stores):
    e0 = torch.cat([b.rows for b in batches(stores, "val", fields=("target",), epoch=0)]).numpy()
    e1 = torch.cat([b.rows for b in batches(stores, "val", fields=("target",), epoch=1)]).numpy()
    assert len(np.unique(e0)) == len(e0) == len(load_split(stores, "val").rows)
    assert sorted(e0) == sorted(e1) and not np.array_equal(e0, e1)


@pytest.mark.parametrize("kwargs, message", [
    ({"fields": ("layers", "speed")}, "unknown field"),
    ({"fields": ("raster",)}, "not in the render store"),
    ({"source": "lidar"}, "source must be"),
])
def test_a_wrong_choice_is_one_clear_error(stores, kwargs, message):
    with pytest.raises(CapsprepError, match=message):
        batches(stores, "val", **kwargs)


def _readme_block(marker: str, page: Path = README) -> str:
    return re.search(rf"<!-- {marker}[^>]*-->\n```python\n(.*?)```", page.read_text(), re.S).group(1)


@pytest.mark.slow  # 9 s: a torch subprocess (fast siblings: the batch shapes' test, the README store example's)
def test_the_readme_examples_train_a_users_model_as_written_beside_their_own_train_and_pipeline(stores, tmp_path):
    # a user's project has its own train.py and pipeline.py: they must shadow nothing of ours (issue 33)
    (tmp_path / "train.py").write_text("raise SystemExit('the user train.py was imported')\n")
    (tmp_path / "pipeline.py").write_text("raise SystemExit('the user pipeline.py was imported')\n")
    loader, dataset = _readme_block("loader-example"), _readme_block("dataset-example")
    assert len(loader.strip().splitlines()) <= 15
    (tmp_path / "use.py").write_text(loader + dataset)
    env = {**os.environ, "CAPSPREP_OUT": str(stores), "OMP_NUM_THREADS": "1"}
    res = subprocess.run([sys.executable, "use.py"], cwd=tmp_path, capture_output=True, text=True, env=env,
                         timeout=300)
    assert res.returncode == 0, res.stderr[-2000:] + res.stdout[-500:]
    ades = [float(v) for v in re.findall(r"ADE ([0-9.]+) m", res.stdout)]
    assert len(ades) == 2 and all(np.isfinite(ades))
    assert re.findall(rf"epoch \d: (\d+) samples, batch \(\d+, 5, {len(DEFAULT)}, 64, 64\)", res.stdout) == \
        [str(len(load_split(stores, "train").rows))] * 2


@pytest.mark.slow  # Lightning's DDP on 2 CPU processes: ~20 s
def test_the_readme_lightning_example_trains_on_two_ddp_ranks_with_equal_steps(stores, tmp_path):
    pytest.importorskip("lightning")
    loader = _readme_block("loader-example").split("for epoch")[0]  # its imports, out, maps and head
    (tmp_path / "use.py").write_text(loader + "from torch.utils.data import DataLoader\nfrom capsprep import "
                                     "StoreDataset\n" + _readme_block("lightning-example", TRAINING))
    env = {**os.environ, "CAPSPREP_OUT": str(stores), "OMP_NUM_THREADS": "1"}
    res = subprocess.run([sys.executable, "use.py"], cwd=tmp_path, capture_output=True, text=True, env=env,
                         timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    steps = dict(re.findall(r"rank (\d): (\d+) steps", res.stdout))
    per_rank = -(-len(load_split(stores, "train").rows) // 2)
    assert steps == {"0": str(2 * -(-per_rank // 32)), "1": str(2 * -(-per_rank // 32))}, res.stdout[-1000:]


def test_the_readme_store_example_opens_a_store_and_its_baselines_as_written(stores, monkeypatch, capsys):
    monkeypatch.setenv("CAPSPREP_OUT", str(stores))
    exec(compile(_readme_block("store-example"), "README store-example", "exec"), {})
    printed = capsys.readouterr().out
    assert "('sample', 'step', 'layer', 'row', 'col')" in printed and "physics_oracle" in printed
    assert re.search(r"\(\d+, 5, 5\)", printed)  # column_array: the states' list column as [N, T, 5]


def test_the_readme_uses_only_the_public_api_and_every_public_name_is_documented():
    import capsprep

    code = "\n".join(re.findall(r"```python\n(.*?)```", README.read_text(), re.S))
    imported = {n.strip() for names in re.findall(r"from capsprep import ([\w, ]+)", code) for n in names.split(",")}
    assert imported and imported <= set(capsprep.__all__), imported - set(capsprep.__all__)
    unused = [n for n in capsprep.__all__ if n != "__version__" and len(re.findall(rf"\b{n}\b", code)) < 2]
    assert unused == [], "each public name is imported and used in a README example"
    assert not re.search(r"(from|import) capsprep\.(pipeline|train)", code)  # internals stay internal
    for name in capsprep.__all__:
        assert name == "__version__" or getattr(capsprep, name).__doc__, f"capsprep.{name} has no docstring"


def test_batches_is_a_dataloader_of_store_dataset(stores):
    from torch.utils.data import DataLoader

    a = [b.rows for b in batches(stores, "val", fields=("target",), seed=3, epoch=1)]
    ds = StoreDataset(stores, "val", fields=("target",), seed=3)
    ds.set_epoch(1)
    b = [x.rows for x in DataLoader(ds, batch_size=32, collate_fn=StoreDataset.collate)]
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
    assert sorted(torch.cat(a).tolist()) == load_split(stores, "val").rows.tolist()  # one process: each once


def test_a_shuffled_sample_owns_its_pixels_so_memory_is_the_buffer_not_the_split(stores):
    """A sample waiting in the shuffle buffer holds its own 5 x 5 x 64 x 64 bytes, never a view into the
    shard it was read with: a view keeps the whole shard alive, and a buffer of 512 samples drawn from
    hundreds of shards then held most of the split."""
    stream = ShardStream(load_split(stores, "train"), buffer=64, shuffle=True)
    for _, layers, _, target in stream:
        assert layers.untyped_storage().nbytes() == layers.numel()
        assert target.untyped_storage().nbytes() == target.numel() * target.element_size()


def test_reading_a_shard_in_pieces_changes_nothing_but_how_much_one_read_decodes(stores, monkeypatch):
    """A read is held under glibc's mmap ceiling (`READ_BYTES`); one inner chunk a read yields the same stream."""
    data = load_split(stores, "train")
    whole = [(r, layers) for r, layers, _, _ in ShardStream(data, buffer=64, seed=3)]
    monkeypatch.setattr(shards, "READ_BYTES", 1)  # no chunk fits: one chunk a read
    reads = []
    inner = stream_module.read_inputs
    monkeypatch.setattr(stream_module, "read_inputs", lambda grp, source, lo, hi, images=True:
                        reads.append(hi - lo) or inner(grp, source, lo, hi, images))
    pieces = [(r, layers) for r, layers, _, _ in ShardStream(data, buffer=64, seed=3)]
    chunk = zarr.open_group(str(data.path), mode="r")["layers"].chunks[0]
    assert max(reads) <= chunk < data.shard_samples  # the shards were read a chunk at a time
    assert [r for r, _ in whole] == [r for r, _ in pieces]
    assert all(torch.equal(a, b) for (_, a), (_, b) in zip(whole, pieces, strict=True))


def test_a_read_is_whole_chunks_a_divisor_of_the_shard_under_the_byte_budget():
    assert rows_per_read(256, 32, 143_360, 24 << 20) == 128  # 7 layers x 5 steps x 64 x 64: half a shard
    assert rows_per_read(256, 32, 100, 24 << 20) == 256  # small rows: the whole shard
    assert rows_per_read(256, 32, 0, 24 << 20) == 256  # no pixels read (states only)
    assert rows_per_read(256, 32, 10**9, 24 << 20) == 32  # not even a chunk fits: one chunk, never less
    assert rows_per_read(96, 32, 1, 64) == 32  # 64 rows would fit, but 64 does not divide a shard of 96


def test_reading_shards_ahead_changes_nothing_but_when_they_are_read(stores):
    """The read-ahead a bucket gets (a thread, a few shards ahead) yields the same samples in the same order."""
    data = load_split(stores, "train")
    on_demand = [(r, layers) for r, layers, _, _ in ShardStream(data, buffer=64, prefetch=0)]
    ahead = [(r, layers) for r, layers, _, _ in ShardStream(data, buffer=64, prefetch=2)]
    assert [r for r, _ in on_demand] == [r for r, _ in ahead]
    assert all(torch.equal(a, b) for (_, a), (_, b) in zip(on_demand, ahead, strict=True))
