"""The model's inputs never see the future: moving every annotation after a time T changes no input
of a sample taken at or before T (its states, its layers, the devkit's raster and agent state), and
changes the targets that reach past T. The proof runs the real stages on a dataroot edited in place."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from capsprep.pipeline.config import InputRepresentationConfig, RenderConfig, TracksConfig
from capsprep.pipeline.stages.input_representation import run_input_representation
from capsprep.pipeline.stages.render import run_render
from capsprep.pipeline.stages.states import run_states
from capsprep.pipeline.stages.tracks import run_tracks

SPLIT = "val"


def _stages(root, out) -> dict[str, np.ndarray]:
    """Every array a model reads, keyed by (instance, sample) so two runs line up row by row."""
    import zarr

    from capsprep.pipeline.store.readers import open_store

    for split in ("train", SPLIT):
        run_tracks(root, "v1.0-trainval", out, split, TracksConfig())
    run_states(out, SPLIT, stats_split=SPLIT)  # statistics of the split itself: T shifts train's too
    run_render(root, out, SPLIT, RenderConfig(shard_samples=64), progress=False)
    run_input_representation(root, "v1.0-trainval", out, SPLIT,
                             InputRepresentationConfig(resolution=1.0, shard_samples=64), progress=False)
    grp, index = open_store(out, SPLIT)
    raster = zarr.open_group(out / "raster" / f"{SPLIT}.zarr", mode="r")
    keys = [f"{i}_{s}" for i, s in zip(index.instance_token, index.sample_token)]
    arrays = {"layers": grp["layers"][:], "states": grp["states"][:], "target": grp["target"][:],
              "raster": raster["raster"][:], "agent_state": raster["agent_state"][:]}
    return {"keys": np.array(keys), **arrays}


def _move_after(root, t_cut: int, shift=(3.0, -2.0)) -> None:
    """Every annotation of a sample later than t_cut moves by `shift` metres (and turns 30 degrees)."""
    vdir = root / "v1.0-trainval"
    later = {s["token"] for s in json.loads((vdir / "sample.json").read_text()) if s["timestamp"] > t_cut}
    anns = json.loads((vdir / "sample_annotation.json").read_text())
    q = [np.cos(np.pi / 12), 0.0, 0.0, np.sin(np.pi / 12)]
    for a in anns:
        if a["sample_token"] in later:
            a["translation"] = [a["translation"][0] + shift[0], a["translation"][1] + shift[1], a["translation"][2]]
            w, x, y, z = a["rotation"]  # compose with a 30-degree yaw: q * r
            a["rotation"] = [q[0] * w - q[3] * z, q[0] * x - q[3] * y, q[0] * y + q[3] * x, q[0] * z + q[3] * w]
    (vdir / "sample_annotation.json").write_text(json.dumps(anns))


@pytest.mark.dataset
def test_moving_the_future_changes_no_input_and_changes_the_targets(tiny_root, tmp_path):
    root = tmp_path / "root"
    shutil.copytree(tiny_root, root)
    samples = {s["token"]: s["timestamp"] for s in json.loads((root / "v1.0-trainval" / "sample.json").read_text())}
    before = _stages(root, tmp_path / "before")
    t0 = np.array([samples[k.split("_")[1]] for k in before["keys"]])
    t_cut = int(np.median(t0))  # half the samples are taken at or before it
    _move_after(root, t_cut)
    after = _stages(root, tmp_path / "after")
    assert list(after["keys"]) == list(before["keys"])

    past = t0 <= t_cut
    assert 10 <= past.sum() < len(past)
    for name in ("layers", "states", "raster", "agent_state"):
        assert np.array_equal(after[name][past], before[name][past]), f"{name} of a sample at or before T changed"
    # The samples within 6 s before T have futures that reach past it: those targets moved
    reaches = past & (t0 + 6_000_000 > t_cut)
    moved = np.abs(after["target"][reaches] - before["target"][reaches]).max(axis=(1, 2))
    assert (moved > 1.0).all(), "a target that reaches past T did not move with the moved annotations"
    # ... and the edit is seen at all: inputs of the samples after T did change
    assert not np.array_equal(after["states"][~past], before["states"][~past])
