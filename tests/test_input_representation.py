"""`capsprep input-representation`: the devkit's own input representation, stored row for row beside the
render store."""

from __future__ import annotations

import shutil
import subprocess
import sys

import numpy as np
import pytest
import zarr

from capsprep.pipeline.config import InputRepresentationConfig
from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.stages.input_representation import run_input_representation
from capsprep.pipeline.store import layout
from capsprep.pipeline.store.readers import open_raster, open_store, read_rows

RES = 1.0  # the `rastered` fixture's: 50x50 px, the devkit's field at its coarsest allowed resolution
CLI = [sys.executable, "-c", "from capsprep.pipeline.cli import main; main()"]


@pytest.fixture(scope="module")
def raster(rastered):
    return rastered


@pytest.fixture(scope="module")
def devkit_input(helper):
    """The devkit's InputRepresentation built the devkit's way (all four maps), independently of ours."""
    from nuscenes.prediction.input_representation.agents import AgentBoxesWithFadedHistory
    from nuscenes.prediction.input_representation.combinators import Rasterizer
    from nuscenes.prediction.input_representation.interface import InputRepresentation
    from nuscenes.prediction.input_representation.static_layers import StaticLayerRasterizer

    return InputRepresentation(StaticLayerRasterizer(helper, resolution=RES),
                               AgentBoxesWithFadedHistory(helper, seconds_of_history=1, resolution=RES), Rasterizer())


def test_the_stored_raster_is_make_input_representation_pixel_for_pixel(raster, devkit_input):
    grp, index, _ = open_raster(raster, "mini_val")
    assert grp["raster"].shape[1:] == (3, 50, 50) and grp.attrs["resolution_m_per_px"] == RES
    for row in np.flatnonzero(index.map_ok.to_numpy())[:4]:
        want = devkit_input.make_input_representation(index.instance_token[row], index.sample_token[row])
        assert np.array_equal(read_rows(grp, "raster", row, row + 1)[0], want.transpose(2, 0, 1))


def test_the_state_vector_is_predict_helpers(raster, helper):
    grp, index, _ = open_raster(raster, "mini_val")
    state = read_rows(grp, "agent_state", 0, len(index))
    for row in range(0, len(index), max(1, len(index) // 8)):
        inst, samp = index.instance_token[row], index.sample_token[row]
        want = [helper.get_velocity_for_agent(inst, samp), helper.get_acceleration_for_agent(inst, samp),
                helper.get_heading_change_rate_for_agent(inst, samp)]
        np.testing.assert_allclose(state[row], np.asarray(want, np.float32), rtol=1e-6, equal_nan=True)
    assert np.isfinite(state[index.map_ok.to_numpy()]).any()


def test_rows_index_and_flags_are_the_render_stores(raster):
    grp, index, render = open_raster(raster, "mini_val")
    rgrp, rindex = open_store(raster, "mini_val")
    assert index.entry.tolist() == rindex.entry.tolist()
    assert index.map_ok.tolist() == rindex.map_ok.tolist()
    for name in ("target", "origin", "issue"):
        assert np.array_equal(grp[name][:], rgrp[name][:])


@pytest.mark.slow  # the shard engine's resume is also render's, tested in make test
def test_a_stopped_run_resumes_to_the_same_store(raster, synth_root, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(raster, out, ignore=shutil.ignore_patterns("raster"))
    cfg = InputRepresentationConfig(resolution=RES, shard_samples=16)
    first = run_input_representation(synth_root, "v1.0-trainval", out, "mini_val", cfg, limit_shards=1, progress=False)
    assert not first["complete"] and not layout.store(out, "raster", "mini_val").exists()  # nothing half-written shows
    rest = run_input_representation(synth_root, "v1.0-trainval", out, "mini_val", cfg, progress=False)
    assert rest["complete"] and rest["written"] == rest["samples"] - 16
    a, b = open_raster(out, "mini_val")[0], open_raster(raster, "mini_val")[0]
    assert np.array_equal(a["raster"][:], b["raster"][:])
    assert np.array_equal(a["agent_state"][:], b["agent_state"][:], equal_nan=True)
    again = run_input_representation(synth_root, "v1.0-trainval", out, "mini_val", cfg, progress=False)
    assert again["written"] is None  # up to date: nothing redone


def test_a_raster_store_of_another_render_is_refused(raster, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(raster, out)
    zarr.open_group(layout.store(out, "raster", "mini_val"), mode="r+").attrs["render_store_id"] = "someone-else"
    redo = f"capsprep input-representation --split mini_val .*--out {out} --overwrite"
    with pytest.raises(CapsprepError, match=f"rows do not match.*{redo}"):
        open_raster(out, "mini_val")


def test_resolution_outside_0_1_is_one_line_and_leaves_the_store(raster):
    before = zarr.open_group(layout.store(raster, "raster", "mini_val"), mode="r").attrs["store_id"]
    for name, bad in (("input-representation", "0"), ("input-representation", "1.5"), ("raster", "-0.1")):
        # "raster", the command's old name, is the same command
        res = subprocess.run([*CLI, name, "--split", "mini_val", "--out", str(raster),
                              "--resolution", bad, "--overwrite"], capture_output=True, text=True)
        assert res.returncode != 0 and len(res.stderr.strip().splitlines()) == 1 and "resolution" in res.stderr
    assert zarr.open_group(layout.store(raster, "raster", "mini_val"), mode="r").attrs["store_id"] == before
    with pytest.raises(ValueError, match=r"\(0, 1\]"):
        InputRepresentationConfig(resolution=0)
