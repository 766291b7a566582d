"""Stage 3: layers agree with the devkit's get_map_mask; the store is sharded, atomic, resumable."""

from __future__ import annotations

import math
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest
import zarr
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import box

from capsprep.pipeline.config import RenderConfig
from capsprep.pipeline.devkit import door
from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.layers import DEFAULT
from capsprep.pipeline.maps.mapcheck import MAP_ISSUES, map_issue, map_issues
from capsprep.pipeline.maps.mapindex import build_map_index
from capsprep.pipeline.maps.raster import render_chunk
from capsprep.pipeline.stages.render import run_render
from capsprep.pipeline.store import layout
from capsprep.pipeline.store.readers import open_store
from tests.conftest import WHOLE_OR_SAMPLE
from tests.geometry import iou, rings

LAYERS = RenderConfig().map_layers


@pytest.mark.parametrize("n", WHOLE_OR_SAMPLE(4))
def test_each_layer_agrees_with_the_devkit_mask_over_mini_val(maps, devkit_masks, n):
    # 4 samples of each map (40 chunks) by default, all 148 of mini_val (740 chunks) in slow
    df, masks = devkit_masks(n)
    idx = {m: build_map_index(maps[m], LAYERS) for m in df.map_name.unique()}
    ious = []
    for r, row_masks in zip(df.itertuples(), masks):
        for c, yaw, devkit in zip(np.stack(r.past_xy), r.past_yaw, row_masks):
            c = (float(c[0]), float(c[1]))
            ours = render_chunk([idx[r.map_name].query(layer, c, 11.0) for layer in LAYERS], c, yaw,
                                (r.size_wlh[1], r.size_wlh[0]), 10.0, 3.0, 60)
            ious.append([iou(ours[i] > 0, devkit[i] > 0) for i in range(4)])
    mean = np.mean(ious, axis=0)
    assert np.all(mean >= 0.97), dict(zip(LAYERS, mean))


@given(st.integers(-25, 25), st.integers(-25, 25), st.integers(1, 40), st.integers(1, 40))
@settings(max_examples=40, deadline=None)
def test_axis_aligned_rectangles_match_the_devkit_pixel_for_pixel(x0, y0, w, h):
    # Vertices on the pixel lattice: rounding (devkit) and sub-pixel (ours) must agree exactly.
    from nuscenes.map_expansion.map_api import NuScenesMapExplorer
    from shapely.geometry import MultiPolygon

    ppm, cx, cy = 3.0, 500.0, 500.0
    rect = box(cx + x0 / ppm, cy + y0 / ppm, cx + (x0 + w) / ppm, cy + (y0 + h) / ppm)
    ours = render_chunk([rings([rect])], (cx, cy), 0.0, (0.0, 0.0), 10.0, ppm, 60)[0] > 0
    local = rect.intersection(box(cx - 10, cy - 10, cx + 10, cy + 10))
    dk = np.zeros((60, 60), np.uint8)
    if not local.is_empty:
        from shapely import affinity

        local = affinity.translate(local, -(cx - 10), -(cy - 10))
        local = affinity.scale(local, ppm, ppm, origin=(0, 0))
        dk = NuScenesMapExplorer.mask_for_polygons(MultiPolygon([local]), dk)
    np.testing.assert_array_equal(ours, dk[::-1] > 0)


@given(st.floats(0, 2 * math.pi), st.floats(3.5, 12.0), st.floats(1.6, 3.0), st.floats(-1, 1), st.floats(-1, 1))
@settings(max_examples=60, deadline=None)
def test_agent_box_area_is_length_times_width_up_to_edge_pixels(yaw, length, width, dx, dy):
    # Each edge lands within half a pixel of the true edge, so the error is bounded by half the
    # perimeter (in px); corners add a few pixels.
    layers = render_chunk([[] for _ in LAYERS], (100.0 + dx, 100.0 + dy), yaw, (length, width), 10.0, 3.0, 60)
    area = (layers[-1] > 0).sum()
    assert abs(area - length * width * 9.0) <= 0.5 * 2 * (length + width) * 3.0 + 6


def test_agent_box_area_is_unbiased_within_a_few_pixels_at_any_heading():
    rng = np.random.default_rng(0)
    for yaw in np.linspace(0, math.pi, 7):
        err = []
        for _ in range(150):
            length, width = rng.uniform(3.5, 12.0), rng.uniform(1.6, 3.0)
            c = (100 + rng.uniform(-1, 1), 100 + rng.uniform(-1, 1))
            area = (render_chunk([[] for _ in LAYERS], c, yaw, (length, width), 10.0, 3.0, 60)[-1] > 0).sum()
            err.append(area - length * width * 9.0)
        assert abs(np.mean(err)) < 8.0, (yaw, np.mean(err))


def test_a_polygon_covering_the_whole_chunk_fills_it():
    big = box(-1000, -1000, 1000, 1000)
    layers = render_chunk([rings([big])] * 4, (3.3, -7.1), 0.3, (4.0, 2.0), 10.0, 3.0, 64)
    assert layers.shape == (5, 64, 64) and np.all(layers[:4] == 255)


def test_holes_stay_empty_and_overlaps_add_up():
    ring = box(-9, -9, 9, 9).difference(box(-3, -3, 3, 3))
    other = box(-1, -1, 1, 1)  # inside the hole of `ring`, from another polygon
    img = render_chunk([rings([ring, other])], (0.0, 0.0), 0.0, (0.0, 0.0), 10.0, 3.0, 60)[0] > 0
    assert img[30, 30] and not img[30, 22] and img[30, 5]


@given(st.floats(-2000, 2000), st.floats(-2000, 2000), st.floats(0, 6.28))
@settings(max_examples=30, deadline=None)
def test_translating_map_and_agent_together_leaves_layers_unchanged(dx, dy, yaw):
    # Shifts by whole pixels (1/3 m steps) keep every vertex at the same sub-pixel phase.
    dx, dy = round(dx * 3) / 3, round(dy * 3) / 3
    polys = [box(-4.1, -30, 3.3, 30), box(-30, 1.2, 30, 8.7).difference(box(0, 3, 2, 5))]
    moved = [box(-4.1 + dx, -30 + dy, 3.3 + dx, 30 + dy),
             box(-30 + dx, 1.2 + dy, 30 + dx, 8.7 + dy).difference(box(dx, 3 + dy, 2 + dx, 5 + dy))]
    a = render_chunk([rings(polys)], (0.5, 0.25), yaw, (4.5, 1.9), 10.0, 3.0, 64)
    b = render_chunk([rings(moved)], (0.5 + dx, 0.25 + dy), yaw, (4.5, 1.9), 10.0, 3.0, 64)
    assert (a != b).sum() <= 2  # float rounding of translated vertices may move a pixel or two


def test_empty_map_regions_give_empty_layers_and_no_drivable_issue():
    layers = render_chunk([[] for _ in LAYERS], (0.0, 0.0), 0.0, (4.5, 1.9), 10.0, 3.0, 64)
    assert not layers[:len(LAYERS)].any() and layers[len(LAYERS)].any()  # the map's are empty, the agent's box not
    t = np.repeat(layers[None], 5, axis=0)
    xy = np.zeros((5, 2))
    assert map_issue(t, DEFAULT, xy, np.zeros(5), np.ones(5, bool), 5) == "no_drivable_area"
    assert map_issue(t, DEFAULT, xy, np.zeros(5), np.array([1, 1, 1, 1, 0], bool), 5) == "off_map_extent"
    assert map_issue(t, DEFAULT, xy * np.nan, np.zeros(5), np.ones(5, bool), 5) == "nonfinite_pose"


def test_a_shard_judged_at_once_gives_each_sample_the_code_it_gets_alone():
    """Every rule, and the first that fires winning, on samples that break one, several or none of them."""
    rng = np.random.default_rng(0)
    n, t_n, d = 400, 5, list(DEFAULT).index("drivable_area")
    layers = np.zeros((n, t_n, len(DEFAULT), 16, 16), np.uint8)
    drivable = rng.random((n, t_n)) < 0.9
    layers[:, :, d][drivable] = 255
    layers[rng.random(n) < 0.2, -1, d, 6:10, 6:10] = 0  # centres off the drivable area
    xy = np.zeros((n, t_n, 2))
    xy[rng.random(n) < 0.05, 0, 0] = np.nan
    yaw = np.where(rng.random((n, t_n)) < 0.01, np.inf, 0.0)
    inside = rng.random((n, t_n)) < 0.95
    hist = rng.integers(1, t_n + 1, n)
    codes = map_issues(layers, DEFAULT, xy, yaw, inside, hist, 0.0)
    alone = [map_issue(layers[k], DEFAULT, xy[k], yaw[k], inside[k], int(hist[k])) for k in range(n)]
    assert [MAP_ISSUES[c] for c in codes] == alone
    assert set(alone) == set(MAP_ISSUES)  # every code is drawn, none by default
    # a padded (unreal) step is never judged: the oldest steps of a one-step history may be off the map
    k = int(np.flatnonzero(np.array(alone) == "")[0])
    inside[k, :-1] = False
    assert map_issue(layers[k], DEFAULT, xy[k], yaw[k], inside[k], 1) == ""
    assert map_issue(layers[k], DEFAULT, xy[k], yaw[k], inside[k], 2) == "off_map_extent"


def test_store_reads_back_with_documented_shapes_dtypes_and_columns(rendered):
    grp, index = open_store(rendered, "mini_val")
    n = len(index)
    L = len(DEFAULT)
    assert grp["layers"].shape == (n, 5, L, 64, 64) and grp["layers"].dtype == np.uint8
    assert grp["layers"].chunks == (8, 5, L, 64, 64) and grp["layers"].shards == (32, 5, L, 64, 64)
    assert grp.attrs["chunk_samples"] == 8 and grp.attrs["map_source"] == "raster"
    assert grp["states"].shape == (n, 5, 5) and grp["target"].shape == (n, 12, 2)
    assert grp.attrs["layer_names"] == ["road_segment", "drivable_area", "lane", "walkway", "lane_divider",
                                        "road_divider", "agent"]
    assert grp.attrs["stats"]["computed_on"] == "train"
    df = pq.read_table(rendered / "render" / "mini_val.index.parquet").to_pandas()
    assert list(df.columns) == ["entry", "instance_token", "sample_token", "scene_name", "map_name", "split",
                                "x", "y", "yaw", "row", "shard", "map_ok", "map_issue"]
    assert (df.row.to_numpy() == np.arange(n)).all()
    assert set(np.unique(grp["layers"][:8])) <= {0, 255}


def test_every_array_names_its_dimensions_and_says_its_units_and_frame_as_its_schema_does(rendered):
    from capsprep import schemas

    grp = zarr.open_group(rendered / "render" / "mini_val.zarr", mode="r")  # plain zarr: no capsprep reader
    doc = schemas.load_doc("render_store")
    assert sorted(a["name"] for a in doc["arrays"]) == sorted(name for name, _ in grp.arrays())
    for a in doc["arrays"]:
        arr = grp[a["name"]]
        assert arr.metadata.dimension_names == tuple(a["dimension_names"]) and len(a["dimension_names"]) == arr.ndim
        assert {k: arr.attrs[k] for k in ("description", "units", "frame")} == {
            k: a[k] for k in ("description", "units", "frame")}
    assert grp["layers"].metadata.dimension_names == ("sample", "step", "layer", "row", "col")


def test_flagged_samples_stay_in_the_store_with_a_reason(processed, synth_root, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(processed / "states", out / "states")
    res = run_render(synth_root, out, "val", RenderConfig(), progress=False)
    _, index = open_store(out, "val")
    assert len(index) == res["samples"] and (~index.map_ok).sum() > 0
    assert set(index.map_issue[~index.map_ok]) <= {"off_map_extent", "no_drivable_area", "agent_off_drivable"}


def test_killed_render_resumes_to_the_same_bytes_as_a_clean_run(processed, synth_root, tmp_path):
    cfg = RenderConfig(shard_samples=8)  # mini_val's ~30 samples: four shards
    clean, resumed = tmp_path / "clean", tmp_path / "resumed"
    for d in (clean, resumed):
        shutil.copytree(processed / "states", d / "states")
    run_render(synth_root, clean, "mini_val", cfg, progress=False)
    # Interrupt after 2 shards (as a kill between shards would), plus a half-written shard left behind.
    part = run_render(synth_root, resumed, "mini_val", cfg, limit_shards=2, progress=False)
    assert part["complete"] is False and not (resumed / "render" / "mini_val.zarr").exists()
    (layout.store_partial(resumed, "render", "mini_val") / ".tmp-shard-5-999").mkdir()
    res = run_render(synth_root, resumed, "mini_val", cfg, workers=2, progress=False)
    assert res["complete"] and res["written"] == res["samples"] - 16
    a, b = zarr.open_group(clean / "render" / "mini_val.zarr"), zarr.open_group(resumed / "render" / "mini_val.zarr")
    for name in ("layers", "states", "target", "history_len", "origin", "issue"):
        np.testing.assert_array_equal(a[name][:], b[name][:])
    assert not layout.store_partial(resumed, "render", "mini_val").exists()


def test_a_store_with_another_config_is_refused_without_overwrite(rendered, synth_root):
    with pytest.raises(CapsprepError, match="--overwrite"):
        run_render(synth_root, rendered, "mini_val", RenderConfig(shard_samples=8), progress=False)
    assert open_store(rendered, "mini_val")[0]["layers"].shards[0] == 32  # old store intact


def test_render_without_states_says_what_to_run(tmp_path, synth_root):
    with pytest.raises(CapsprepError, match="capsprep states --split val"):
        run_render(synth_root, tmp_path, "val", RenderConfig(), progress=False)


def test_a_map_without_a_layer_is_a_clear_error(maps):
    class NoWalkway:
        map_name = "x"
        canvas_edge = (1, 1)

    with pytest.raises(CapsprepError, match="walkway"):
        build_map_index(NoWalkway(), ("walkway",))


def test_a_broken_map_json_stops_render_with_one_line_and_keeps_the_store(processed, synth_root, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(processed / "states", out / "states")
    root = tmp_path / "root"
    shutil.copytree(synth_root, root, ignore=shutil.ignore_patterns("samples", "sweeps"))
    run_render(root, out, "mini_val", RenderConfig(), progress=False)
    before = open_store(out, "mini_val")[0]["layers"][:]
    for name in ("boston-seaport", "singapore-onenorth"):  # whichever map the split is on
        (root / "maps" / "expansion" / f"{name}.json").write_text('{"version": "1.3"')
    with pytest.raises(CapsprepError, match="not valid JSON"):
        run_render(root, out, "mini_val", RenderConfig(), overwrite=True, progress=False)
    np.testing.assert_array_equal(open_store(out, "mini_val")[0]["layers"][:], before)


def test_a_states_table_rewritten_while_render_runs_is_refused_and_the_store_kept(processed, synth_root, tmp_path,
                                                                                  monkeypatch):
    """The index's names are read once the shards are in: from the table the shards were drawn from, or not at all."""
    from capsprep.pipeline.stages import render

    out = tmp_path / "out"
    shutil.copytree(processed / "states", out / "states")
    run_render(synth_root, out, "mini_val", RenderConfig(), progress=False)
    before = open_store(out, "mini_val")[1]
    table = layout.table(out, "states", "mini_val")
    drawn = render._render_rows

    def rewrite_then_draw(data, cfg):  # another states run lands mid-render: fewer rows, in another order
        t = pq.read_table(table)
        pq.write_table(t.take(list(range(t.num_rows - 1, 0, -1))).replace_schema_metadata(t.schema.metadata), table)
        return drawn(data, cfg)

    monkeypatch.setattr(render, "_render_rows", rewrite_then_draw)
    with pytest.raises(CapsprepError, match="changed while render mini_val ran"):
        run_render(synth_root, out, "mini_val", RenderConfig(), overwrite=True, progress=False)
    assert open_store(out, "mini_val")[1].equals(before)


def test_map_json_missing_is_a_clear_error(tmp_path):
    with pytest.raises(CapsprepError, match="missing"):
        door.open_map(tmp_path, "boston-seaport")


@pytest.mark.slow
def test_render_killed_with_sigkill_resumes_to_a_clean_runs_arrays(processed, synth_root, tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    clean, killed = tmp_path / "clean", tmp_path / "killed"
    for d in (clean, killed):
        shutil.copytree(processed / "states", d / "states")
    run_render(synth_root, clean, "val", RenderConfig(shard_samples=16), progress=False)
    cmd = [sys.executable, "-c", "from capsprep.pipeline.cli import main; main()", "render", "--split", "val",
           "--shard-samples", "16", "--dataroot", str(synth_root), "--out", str(killed)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    marks = layout.store_partial(killed, "render", "val") / ".committed"
    deadline = time.time() + 120
    while time.time() < deadline and not (marks.is_dir() and len(list(marks.iterdir())) >= 3):
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (killed / "render" / "val.zarr").exists()  # nothing half-written is visible
    done_before = len(list(marks.iterdir()))
    res = run_render(synth_root, killed, "val", RenderConfig(shard_samples=16), progress=False)
    assert res["complete"] and res["written"] <= res["samples"] - 16 * done_before
    a, b = zarr.open_group(clean / "render" / "val.zarr"), zarr.open_group(killed / "render" / "val.zarr")
    for name in ("layers", "states", "target", "history_len", "origin", "issue"):
        np.testing.assert_array_equal(a[name][:], b[name][:])


def test_the_chunk_memo_gives_the_bytes_of_a_crop_made_afresh_and_saves_the_repeated_ones(processed, synth_root,
                                                                                          monkeypatch):
    """A track's consecutive entries share three of their five observed steps: a shard crops each pose once."""
    from capsprep.pipeline.maps import raster
    from capsprep.pipeline.stages import render
    from capsprep.pipeline.store import parquet

    cfg = RenderConfig()
    table, _ = parquet.read_table(layout.table(processed, "states", "mini_val"), "states", "")
    n = min(64, table.num_rows)
    data = {k: parquet.column_array(table, k)[:n] for k in ("past_xy", "past_yaw", "size_wlh", "history_len",
                                                            "states", "target_xy")}
    data["map_name"] = table.column("map_name").to_numpy()[:n]
    render.load_maps(synth_root, sorted(set(data["map_name"])), cfg, processed, progress=False)
    crops = []
    monkeypatch.setattr(render, "crop_layers", lambda *a, **k: crops.append(1) or raster.crop_layers(*a, **k))
    memoised = render._render_rows(data, cfg)["layers"]
    with_memo, crops[:] = len(crops), []
    for k in range(n):  # each sample alone, every chunk made afresh
        full = render.render_sample(render.loaded_map(data["map_name"][k]), data["past_xy"][k], data["past_yaw"][k],
                                    data["size_wlh"][k], cfg)
        assert np.array_equal(memoised[k], full[:, render.stored(cfg)])
    assert with_memo < 0.8 * len(crops)  # the memo saved a fifth of the crops or more
