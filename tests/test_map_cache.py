"""The per-map raster cache: chunks cut from each map drawn once agree with the polygons and the devkit;
the cache is keyed, checked and rebuilt, never read stale or damaged."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
import zarr
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import box

from capsprep.pipeline.config import RenderConfig
from capsprep.pipeline.maps import map_cache
from capsprep.pipeline.maps.mapindex import build_map_index
from capsprep.pipeline.maps.raster import Lattice, agent_boxes, crop_chunk, rasterise_tile, render_chunk, to_out_px
from capsprep.pipeline.stages.render import run_render
from capsprep.pipeline.store.readers import open_store
from tests.conftest import WHOLE_OR_SAMPLE
from tests.geometry import iou, rings

LAYERS = RenderConfig().map_layers
PPM = 3.0  # the module's caches: the paper's resolution, the finer of the two windows'


@pytest.fixture(scope="module")
def cached(synth_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("cache")
    return out, {m: map_cache.open_map_raster(synth_root, out, m, LAYERS, PPM, progress=False)
                 for m in ("boston-seaport", "singapore-onenorth")}


@given(st.integers(-25, 25), st.integers(-25, 25), st.integers(1, 40), st.integers(1, 40),
       st.integers(-6, 6), st.integers(-6, 6))
@settings(max_examples=40, deadline=None)
def test_a_chunk_on_the_lattice_is_the_polygons_chunk_pixel_for_pixel(x0, y0, w, h, dx, dy):
    # Rectangles with vertices on the lattice, a chunk centre on it: the slice equals render_chunk.
    ppm = 3.0
    rect = box(x0 / ppm, y0 / ppm, (x0 + w) / ppm, (y0 + h) / ppm)
    lat = Lattice.covering((-30.0, -30.0, 30.0, 30.0), ppm)
    cov = rasterise_tile(rings([rect]), lat, 0, 0, max(lat.height, lat.width))[:lat.height, :lat.width, None]
    centre = (dx / ppm, dy / ppm)
    ours = crop_chunk(cov, lat, centre, 10.0)[:, :, 0]
    ref = render_chunk([rings([rect])], centre, 0.0, (0.0, 0.0), 10.0, ppm, 60)[0]
    np.testing.assert_array_equal(ours, ref)


@pytest.mark.parametrize("n", WHOLE_OR_SAMPLE(4))
def test_each_layer_agrees_with_the_devkit_mask_over_mini_val(devkit_masks, cached, n):
    _, rasters = cached
    # the same chunks as the polygons' check (test_render.py): 60 by default, all 740 of mini_val in slow
    df, masks = devkit_masks(n)
    assert df.map_name.nunique() == 2
    ious = []
    for r, row_masks in zip(df.itertuples(), masks):
        mr = rasters[r.map_name]
        for c, devkit in zip(np.stack(r.past_xy), row_masks):
            c = (float(c[0]), float(c[1]))
            ours = crop_chunk(mr.pixels, mr.lattice, c, 10.0).transpose(2, 0, 1)
            ious.append([iou(ours[i] > 0, devkit[i] > 0) for i in range(4)])
    mean = np.mean(ious, axis=0)
    assert np.all(mean >= 0.97), dict(zip(LAYERS, mean))


def test_heading_up_chunks_agree_with_the_turned_polygons(processed, maps, cached):
    _, rasters = cached
    df = pq.read_table(processed / "tracks" / "mini_val.parquet").to_pandas().iloc[:20]
    idx = {m: build_map_index(maps[m], LAYERS) for m in df.map_name.unique()}
    ious = []
    for r in df.itertuples():
        mr = rasters[r.map_name]
        for c, yaw in zip(np.stack(r.past_xy), r.past_yaw):
            c = (float(c[0]), float(c[1]))
            ref = render_chunk([idx[r.map_name].query(layer, c, 16.0) for layer in LAYERS], c, yaw, (0.0, 0.0),
                               10.0, 3.0, 60, rotate=True)
            ours = crop_chunk(mr.pixels, mr.lattice, c, 10.0, yaw - math.pi / 2).transpose(2, 0, 1)
            ious.append([iou(ours[i] > 0, ref[i] > 0) for i in range(4)])
    mean = np.mean(ious, axis=0)
    # Two resamplings (map lattice, then the turned chunk): thin walkways lose most (measured 0.94-0.95).
    assert np.all(mean[:3] >= 0.97) and mean[3] >= 0.9, dict(zip(LAYERS, mean))


def test_outside_the_map_raster_is_empty_and_the_edge_is_cut_cleanly():
    lat = Lattice.covering((0.0, 0.0, 30.0, 30.0), 3.0)
    cov = np.full((lat.height, lat.width, 4), 255, np.uint8)
    assert not crop_chunk(cov, lat, (500.0, 500.0), 10.0).any()
    half = crop_chunk(cov, lat, (-0.1, 15.0), 10.0)  # the raster's west edge through the middle
    assert half[:, :25].max() == 0 and half[:, 35:].min() == 255


def test_nearest_resize_and_agent_boxes_match_what_they_replace():
    rng = np.random.default_rng(0)
    img = (rng.random((5, 60, 60)) > 0.5).astype(np.uint8) * 255
    ref = np.stack([cv2.resize(m, (64, 64), interpolation=cv2.INTER_NEAREST) for m in img])
    np.testing.assert_array_equal(to_out_px(img, 64), ref)
    # a shard's block at once (the images stacked in one column) is each image resized alone, up or down,
    # to a power of two or not
    for raw, out in ((60, 64), (63, 64), (61, 64), (200, 64), (30, 64), (64, 60), (60, 100), (99, 32)):
        block = (rng.random((7, 5, 3, raw, raw)) > 0.5).astype(np.uint8)
        alone = np.stack([cv2.resize(m, (out, out), interpolation=cv2.INTER_NEAREST)
                          for m in block.reshape(-1, raw, raw)]).reshape(7, 5, 3, out, out)
        np.testing.assert_array_equal(to_out_px(block, out), alone)
        np.testing.assert_array_equal(to_out_px(block[:, ::2], out), alone[:, ::2])  # a strided view
    xy, yaw = rng.uniform(-50, 50, (6, 2)), rng.uniform(-3, 3, 6)
    xy[2] = np.nan  # a non-finite pose draws nothing
    boxes = agent_boxes(xy, yaw, (4.5, 1.9), 10.0, 3.0)
    assert not boxes[2].any()
    for t in (0, 1, 3):
        one = render_chunk([], (float(xy[t, 0]), float(xy[t, 1])), float(yaw[t]), (4.5, 1.9), 10.0, 3.0, 60)[0]
        np.testing.assert_array_equal(boxes[t], one)


def test_a_map_built_in_small_tiles_equals_one_built_in_one_tile(synth_root, cached, tmp_path, monkeypatch):
    _, rasters = cached
    monkeypatch.setattr(map_cache, "TILE_PX", 300)  # ~50 tiles: a city map's tiling, on the embedded map
    tiled = map_cache.open_map_raster(synth_root, tmp_path, "boston-seaport", LAYERS, 3.0, progress=False)
    whole = rasters["boston-seaport"]
    assert tiled.lattice == whole.lattice
    diff = (np.asarray(tiled.pixels) > 127) != (np.asarray(whole.pixels) > 127)
    assert diff.mean() < 1e-5, diff.sum()  # fillPoly walks clipped sloped edges from other starts: a few pixels


def test_the_cache_is_reused_and_rebuilt_for_another_map_file_or_resolution(synth_root, tmp_path, capsys):
    import shutil

    root = tmp_path / "root"
    shutil.copytree(synth_root / "maps", root / "maps")
    out = tmp_path / "out"
    first = map_cache.open_map_raster(root, out, "singapore-onenorth", LAYERS, 3.0, progress=False)
    files = sorted(p.name for p in (out / "map_cache").iterdir())
    stamp = (out / "map_cache" / files[0]).stat().st_mtime_ns
    again = map_cache.open_map_raster(root, out, "singapore-onenorth", LAYERS, 3.0, progress=False)
    assert sorted(p.name for p in (out / "map_cache").iterdir()) == files
    assert (out / "map_cache" / files[0]).stat().st_mtime_ns == stamp  # not rebuilt
    np.testing.assert_array_equal(first.pixels, again.pixels)
    other = map_cache.open_map_raster(root, out, "singapore-onenorth", LAYERS, 2.0, progress=False)
    assert other.lattice.ppm == 2.0 and len(list((out / "map_cache").glob("*.zarr"))) == 2  # both kept
    # Another map file (an edit: one polygon moved): another key; the old 3 px/m cache is stale, removed.
    path = root / "maps" / "expansion" / "singapore-onenorth.json"
    obj = json.loads(path.read_text())
    obj["node"][0]["x"] += 5.0
    path.write_text(json.dumps(obj))
    moved = map_cache.open_map_raster(root, out, "singapore-onenorth", LAYERS, 3.0, progress=False)
    names = sorted(p.name for p in (out / "map_cache").glob("*.zarr"))
    assert len(names) == 2 and files[1] not in names  # the 2 px/m one and the new 3 px/m one
    assert moved.lattice.ppm == 3.0
    assert capsys.readouterr().err == ""  # a new key is not damage: no note


@pytest.mark.parametrize("damage", ["truncate", "flip"])
def test_a_damaged_cache_is_rebuilt_with_a_note_never_read(synth_root, tmp_path, capsys, damage):
    good = map_cache.open_map_raster(synth_root, tmp_path, "singapore-onenorth", LAYERS, 3.0, progress=False)
    want = np.array(good.pixels)
    del good
    store = next((tmp_path / "map_cache").glob("*.zarr"))
    shard = max((p for p in store.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    data = bytearray(shard.read_bytes())
    if damage == "truncate":
        shard.write_bytes(bytes(data[: len(data) // 2]))
    else:
        data[len(data) // 2 + 7] ^= 0xFF
        shard.write_bytes(bytes(data))
    again = map_cache.open_map_raster(synth_root, tmp_path, "singapore-onenorth", LAYERS, 3.0, progress=False)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "rebuilding" in err[0] and store.name in err[0]
    np.testing.assert_array_equal(again.pixels, want)


def test_a_raster_render_agrees_with_the_polygons_render(processed, synth_root, tmp_path):
    import shutil

    shutil.copytree(processed / "states", tmp_path / "states")
    stores = {}
    for source in ("polygons", "raster"):
        out = tmp_path / source
        shutil.copytree(tmp_path / "states", out / "states")
        # Two workers forked after the map cache was built in this process (cv2 once hung them there).
        run_render(synth_root, out, "mini_val", RenderConfig(shard_samples=32, map_source=source), workers=2,
                   progress=False)
        stores[source] = open_store(out, "mini_val")
    (a, ia), (b, ib) = stores["polygons"], stores["raster"]
    assert a.attrs["map_source"] == "polygons" and b.attrs["map_source"] == "raster"
    la, lb = a["layers"][:] > 0, b["layers"][:] > 0
    ious = [iou(la[:, :, i], lb[:, :, i]) for i in range(4)]
    assert min(ious) >= 0.97, ious
    np.testing.assert_array_equal(la[:, :, 4], lb[:, :, 4])  # the agent is drawn the same way
    assert (ia.map_issue == ib.map_issue).mean() >= 0.98
    for name in ("states", "target", "origin", "history_len"):
        np.testing.assert_array_equal(zarr.open_group(a.store_path, mode="r")[name][:], b[name][:])


def test_the_cache_is_compressed_tiles_and_crops_read_the_same_as_the_raw_raster(cached):
    out, rasters = cached
    mr = rasters["boston-seaport"]
    store = next((out / "map_cache").glob("boston-seaport-*.zarr"))
    meta = json.loads(store.with_suffix(".json").read_text())
    assert meta["bytes"] * 50 < meta["raw_bytes"]  # measured ~300x on the embedded maps
    raw = np.asarray(mr.pixels)
    assert raw.shape == mr.pixels.shape and raw.max() == 255
    rng = np.random.default_rng(0)
    w, h = mr.canvas
    for _ in range(40):
        c, yaw = (float(rng.uniform(0, w)), float(rng.uniform(0, h))), float(rng.uniform(-3, 3))
        for angle in (0.0, yaw):
            np.testing.assert_array_equal(crop_chunk(mr.pixels, mr.lattice, c, 10.0, angle),
                                          crop_chunk(raw, mr.lattice, c, 10.0, angle))
    window = mr.pixels[250:530, 700:1030]  # across tile borders
    np.testing.assert_array_equal(window, raw[250:530, 700:1030])


def test_decoded_tiles_share_one_budget_per_process_over_every_map(tmp_path, monkeypatch):
    """The tile cache is bounded per process whatever the number of maps: four city maps once each kept
    their own 128 tiles, and render's memory grew with how much of them a split covered."""
    from capsprep.pipeline.maps import tiles

    monkeypatch.setattr(tiles, "CACHE_TILES", 3)
    monkeypatch.setattr(tiles, "_CACHE", type(tiles._CACHE)())
    maps = []
    for k in range(2):
        arr = tiles.create(tmp_path / f"m{k}.zarr", 2 * tiles.TILE, 2 * tiles.TILE, 1)
        full = np.arange(4 * tiles.TILE ** 2, dtype=np.uint32).reshape(2 * tiles.TILE, 2 * tiles.TILE, 1)
        arr[:] = ((full + k) % 251).astype(np.uint8)
        maps.append((tiles.TiledLayers(tmp_path / f"m{k}.zarr"), ((full + k) % 251).astype(np.uint8)))
    for raster, want in maps:
        for r in (0, tiles.TILE):
            for c in (0, tiles.TILE):
                np.testing.assert_array_equal(raster[r:r + 7, c:c + 9], want[r:r + 7, c:c + 9])
                assert len(tiles._CACHE) <= 3


def test_a_crop_warps_only_the_layers_its_tiles_draw_and_gives_the_same_bytes(tmp_path, monkeypatch):
    """A layer with no pixel in the tiles under a crop (the embedded maps draw no dividers) is not warped: its
    chunk is zeros, as the warp would give. Each layer is warped alone: six layers of which the tiles draw four
    cost four warps, not six."""
    from capsprep.pipeline.maps import tiles

    t = tiles.TILE
    arr = tiles.create(tmp_path / "m.zarr", 2 * t, 2 * t, 6)
    raw = np.zeros((2 * t, 2 * t, 6), np.uint8)
    raw[:, :, 0] = 255  # everywhere
    raw[100:300, 100:300, 1] = 200  # the first tile only
    raw[t + 50:t + 90, :, 4] = 255  # the second row of tiles only
    arr[:] = raw
    pixels = tiles.TiledLayers(tmp_path / "m.zarr")
    assert pixels.live(slice(0, 60), slice(0, 60)) == 0b000011
    assert pixels.live(slice(t - 10, t + 10), slice(0, 60)) == 0b010011  # across two tiles: both tiles' layers
    assert pixels.live(slice(t, t + 60), slice(t, t + 60)) == 0b010001
    warps = []
    real_warp = cv2.warpAffine
    monkeypatch.setattr(cv2, "warpAffine", lambda src, *a, **k: warps.append(src.ndim) or real_warp(src, *a, **k))
    lat = Lattice(3.0, 0, 2 * t, 2 * t, 2 * t)
    for centre in ((40.0, 2 * t / 3 - 60), (t / 3 + 20, t / 3 - 20), (90.0, 250.0)):
        for angle in (0.3, -1.2):
            warps.clear()
            tiled = crop_chunk(pixels, lat, centre, 10.0, angle)
            n_tiled = len(warps)
            whole = crop_chunk(raw, lat, centre, 10.0, angle)
            np.testing.assert_array_equal(tiled, whole)
            assert n_tiled < 6 and len(warps) - n_tiled == 6 and set(warps) == {2}  # one layer a warp


def test_with_workers_to_spare_the_missing_caches_are_built_in_parallel_and_equal_the_sequential_ones(
        synth_root, cached, tmp_path, capsys, monkeypatch):
    from capsprep.pipeline.stages import render

    names = ["boston-seaport", "singapore-onenorth"]
    monkeypatch.setattr(render, "_MAPS", {})
    render.load_maps(synth_root, names, RenderConfig(px_per_m=PPM), tmp_path, progress=True, workers=2)
    out = capsys.readouterr().out
    assert "map caches: 2 built on 2 workers" in out and "map raster" not in out  # none was built again after
    sequential, _ = cached
    for name in names:
        a = sorted((sequential / "map_cache").glob(f"{name}-*.zarr"))
        b = sorted((tmp_path / "map_cache").glob(f"{name}-*.zarr"))
        assert [p.name for p in a] == [p.name for p in b]
        files = sorted(p.relative_to(a[0]) for p in a[0].rglob("*") if p.is_file())
        assert files and all((a[0] / f).read_bytes() == (b[0] / f).read_bytes() for f in files)
    # built already: nothing is forked again
    monkeypatch.setattr(render, "_MAPS", {})
    render.load_maps(synth_root, names, RenderConfig(px_per_m=PPM), tmp_path, progress=True, workers=2)
    assert "map caches:" not in capsys.readouterr().out
