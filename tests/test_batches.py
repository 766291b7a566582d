"""The public loader (`train.data.batches`): named fields, only the chosen arrays read, and the README's
example runs as written."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.errors import CapsprepError
from train.data.batches import batches
from train.data.stream import ShardStream, load_split

README = Path(__file__).resolve().parents[1] / "README.md"


def test_a_batch_has_the_named_fields_with_their_documented_shapes(stores):
    b = next(iter(batches(stores, "train", batch_size=8)))
    assert b.layers.shape == (8, 5, 5, 64, 64) and b.layers.dtype == torch.uint8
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


def test_the_readme_example_trains_a_users_model_as_written(stores):
    block = re.search(r"<!-- loader-example[^>]*-->\n```python\n(.*?)```", README.read_text(), re.S).group(1)
    assert len(block.strip().splitlines()) <= 14
    env = {**os.environ, "CAPSPREP_OUT": str(stores), "OMP_NUM_THREADS": "1"}
    res = subprocess.run([sys.executable, "-c", block], capture_output=True, text=True, env=env, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    ades = [float(v) for v in re.findall(r"ADE ([0-9.]+) m", res.stdout)]
    assert len(ades) == 2 and all(np.isfinite(ades))
