"""Layers as data: any map layer the devkit knows is one word of `capsprep render --layers`, and everything
downstream (the store, the broken-map check, the model's channels, the checkpoint, the pictures) reads the
store's `layer_names`."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from capsprep.pipeline import layers
from capsprep.pipeline.store import readers
from tests.cli import capsprep, capstrain

SEVEN = ("ped_crossing", "lane_centerline", "road_segment", "lane", "walkway", "stop_line", "agent")  # no drivable


def _preprocess(root, out, *render_args, splits=("train", "train_val", "val")):
    for split in splits:
        for args in (("tracks", "--split", split), ("states", "--split", split),
                     ("render", "--split", split, *render_args)):
            r = capsprep(*args, "--dataroot", root, "--out", out)
            assert r.returncode == 0, r.stderr


@pytest.fixture(scope="module")
def two_renders(tiny_root, tmp_path_factory):
    """The tiny dataroot preprocessed twice: the default layers (the paper's five and the dividers), and seven
    others without drivable_area."""
    default, seven = tmp_path_factory.mktemp("default"), tmp_path_factory.mktemp("seven")
    _preprocess(tiny_root, default)
    _preprocess(tiny_root, seven, "--layers", ",".join(SEVEN))
    return default, seven


def test_the_store_holds_the_chosen_layers_in_their_order_and_the_default_is_the_papers_five_and_the_dividers(
        two_renders):
    default, seven = two_renders
    (gd, idd), (g7, i7) = readers.open_store(default, "val"), readers.open_store(seven, "val")
    assert idd.entry.tolist() == i7.entry.tolist()
    assert layers.DEFAULT == (*layers.PAPER[:-1], "lane_divider", "road_divider", layers.AGENT)
    assert tuple(gd.attrs["layer_names"]) == layers.DEFAULT and gd["layers"].shape[2] == 7
    assert tuple(g7.attrs["layer_names"]) == SEVEN and g7["layers"].shape[2] == 7
    a, b = gd["layers"][:], g7["layers"][:]
    for name in ("road_segment", "lane", "walkway", "agent"):  # a layer is the same pixels in either store
        np.testing.assert_array_equal(a[:, :, layers.DEFAULT.index(name)], b[:, :, SEVEN.index(name)], err_msg=name)
    assert b[:, :, SEVEN.index("lane_centerline")].any() and b[:, :, SEVEN.index("ped_crossing")].any()
    # the broken-map check reads drivable_area by name, drawn for it though this store does not keep it
    np.testing.assert_array_equal(gd["issue"][:], g7["issue"][:])
    assert gd.attrs["inputs_hash"] != g7.attrs["inputs_hash"] and g7.attrs["config"]["layers"] == list(SEVEN)


def test_a_lane_centre_line_is_drawn_line_width_wide(synth_root):
    from capsprep.pipeline.devkit import door
    from capsprep.pipeline.maps.mapindex import layer_polygons

    nmap = door.open_map(synth_root, "boston-seaport")
    tokens = [r["token"] for r in (*nmap.lane, *nmap.lane_connector)]
    length = sum(np.hypot(*np.diff(np.asarray(p)[:, :2], axis=0).T).sum()
                 for p in nmap.discretize_lanes(tokens, layers.CENTERLINE_STEP_M).values())
    for width in (0.5, 1.0):
        area = sum(p.area for p in layer_polygons(nmap, "lane_centerline", line_width_m=width))
        assert area == pytest.approx(width * length, rel=0.02)


def test_seven_layers_train_evaluate_and_draw_and_a_checkpoint_refuses_a_store_of_other_layers(two_renders, tiny_root,
                                                                                              tmp_path):
    default, seven = two_renders
    run = tmp_path / "run"
    r = capstrain("fit", "--model", "capsule", "--out", seven, "--run-dir", run, "--epochs", "1", "--batch-size", "8",
                  "--max-train-samples", "16", "--max-val-samples", "8", "--train-split", "train_val",
                  "--val-split", "val")
    assert r.returncode == 0, r.stderr
    config = json.loads((run / "config.json").read_text())
    assert tuple(config["model"]["layer_names"]) == SEVEN
    other = shutil.copytree(default, tmp_path / "default")
    for out in (seven, other):
        assert capsprep("baselines", "--split", "train", "--dataroot", tiny_root, "--out", out).returncode == 0
    r = capstrain("eval", "--out", seven, "--run-dir", run, "--split", "train")
    assert r.returncode == 0, r.stderr
    assert (run / "trajectories.png").stat().st_size > 0
    r = capsprep("show", "--split", "val", "--index", "0", "--dataroot", tiny_root, "--out", seven, "--png",
                 tmp_path / "seven.png")
    assert r.returncode == 0 and (tmp_path / "seven.png").stat().st_size > 0, r.stderr
    # the same checkpoint on the default layers: refused, naming both lists
    from capsprep.pipeline.errors import CapsprepError
    from capsprep.train.eval.report import evaluate

    with pytest.raises(CapsprepError) as refused:
        evaluate(other, run, "train")
    assert ",".join(SEVEN) in str(refused.value) and ",".join(layers.DEFAULT) in str(refused.value)
    # from the command line an --out other than the run's own stores is one line before that
    r = capstrain("eval", "--out", other, "--run-dir", run, "--split", "train")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "this run trained on" in r.stderr


@pytest.mark.parametrize("given, says", [("road_segment,crosswalk,agent", "unknown layer(s) crosswalk"),
                                         ("lane,lane,agent", "given twice")])
def test_an_unknown_or_repeated_layer_is_one_line_before_any_work(tiny_root, tmp_path, given, says):
    r = capsprep("render", "--split", "val", "--layers", given, "--dataroot", tiny_root, "--out", tmp_path / "out")
    assert r.returncode != 0 and says in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "out" / "render").exists()


def test_a_rerun_with_other_layers_is_refused_without_overwrite_never_mixed(two_renders, tiny_root, tmp_path):
    default, _ = two_renders
    out = shutil.copytree(default, tmp_path / "out")
    r = capsprep("render", "--split", "val", "--layers", "lane,agent", "--dataroot", tiny_root, "--out", out)
    assert r.returncode != 0 and "--overwrite" in r.stderr
    assert tuple(readers.open_store(out, "val")[0].attrs["layer_names"]) == layers.DEFAULT


def test_every_known_layer_has_a_colour_and_loads_from_a_devkit_map(synth_root):
    """The one table is complete: a name it knows draws (line layers as width-wide polygons) and has a colour."""
    from capsprep.pipeline.devkit import door
    from capsprep.pipeline.maps.mapindex import build_map_index

    assert set(layers.COLOURS) == set(layers.KNOWN)
    index = build_map_index(door.open_map(synth_root, "boston-seaport"), layers.map_layers(layers.KNOWN))
    assert set(index.layers) == set(layers.KNOWN) - {layers.AGENT}
    for name in ("drivable_area", "lane", "ped_crossing", "stop_line", "lane_centerline"):  # what the map holds
        assert index.layers[name].rings, name


def test_a_run_reads_the_layers_it_names_from_a_store_that_holds_more_and_any_store_that_holds_them(
        two_renders, tiny_root, tmp_path):
    """`fit --layers`: the model's channels are those layers, by name and in that order, whatever else the store
    holds; the checkpoint then scores on another store that holds them (here the default's seven), and a layer the
    store lacks is one line before any run file is written. The paper profile reads the paper's five."""
    from capsprep.train.data.stream import ShardStream, load_split, with_layers

    default, seven = two_renders
    four = ("agent", "lane", "road_segment", "walkway")  # a subset of both stores, in an order of neither
    data = with_layers(load_split(seven, "val"), four)
    _, got, _, _ = next(iter(ShardStream(data, shuffle=False, buffer=0)))
    g, _ = readers.open_store(seven, "val")
    np.testing.assert_array_equal(got.numpy(), g["layers"][int(data.rows[0])][:, [SEVEN.index(n) for n in four]])
    run = tmp_path / "run"
    r = capstrain("fit", "--model", "capsule", "--out", seven, "--run-dir", run, "--epochs", "1", "--batch-size", "8",
                  "--max-train-samples", "16", "--max-val-samples", "8", "--train-split", "train_val",
                  "--val-split", "val", "--layers", ",".join(four))
    assert r.returncode == 0, r.stderr
    assert tuple(json.loads((run / "config.json").read_text())["model"]["layer_names"]) == four
    other = shutil.copytree(default, tmp_path / "default")
    assert capsprep("baselines", "--split", "train", "--dataroot", tiny_root, "--out", other).returncode == 0
    from capsprep.train.eval.report import evaluate

    results = evaluate(other, run, "train", allow_changed_stores=True)["results"]  # the default holds all four
    assert np.isfinite(results["capsule"]["ade"]).all()
    r = capstrain("fit", "--model", "capsule", "--out", seven, "--run-dir", tmp_path / "no", "--epochs", "1",
                  "--train-split", "train_val", "--val-split", "val", "--layers", "drivable_area,agent")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "not drivable_area" in r.stderr
    assert not [p.name for p in (tmp_path / "no").glob("*") if not p.name.startswith(".")], "a run file was written"


@pytest.mark.slow  # 10 s: two fits (fast sibling: test_preprocess's summary, quick's seven channels against five)
def test_the_paper_profile_reads_the_papers_five_of_the_default_store_and_quick_reads_all_with_a_z_floor(
        two_renders, tmp_path):
    default, _ = two_renders
    for profile, names, floor in (("paper", layers.PAPER, 0.0), ("quick", layers.DEFAULT, 0.01)):
        run = tmp_path / profile
        r = capstrain("fit", "--profile", profile, "--out", default, "--run-dir", run, "--epochs", "1",
                      "--batch-size", "8", "--max-train-samples", "8", "--max-val-samples", "8",
                      "--train-split", "train_val", "--val-split", "val")
        assert r.returncode == 0, r.stderr
        model = json.loads((run / "config.json").read_text())["model"]
        assert (tuple(model["layer_names"]), model["z_floor"]) == (names, floor), profile
