"""Map crops with no trajectory (`capsprep crops`) and the map encoder pretrained on them (`capstrain
pretrain-map`): the crops sit on lanes as a vehicle's chunks do, the store is reproducible and never replaced by
surprise, and the pretrained encoder is what `fit --init-from --init-parts encoder` takes."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import zarr

from capsprep.pipeline.layers import AGENT, DEFAULT
from capsprep.train.config import PROFILES, PretrainMapConfig
from capsprep.train.data.crops import open_crops
from capsprep.train.engine import checkpoint
from capsprep.train.engine.init_from import apply, keys_to_copy, open_source
from capsprep.train.engine.pretrain_map import MapDecoder, as_seen, model_config, patch_mask, pretrain_map, reconstruct
from capsprep.train.models.registry import get_model
from tests import cli
from tests.test_faults import one_line

QUICK_MAP = PROFILES["quick"].model


@pytest.fixture(scope="module")
def crops_out(synth_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("crops") / "out"
    r = cli.capsprep("crops", "--dataroot", synth_root, "--out", out, "--crops", "400")
    assert r.returncode == 0, r.stderr
    assert "crops: 400 crops (" in r.stdout and f"{len(DEFAULT)} layers" in r.stdout
    return out


@pytest.fixture(scope="module")
def pretrained(crops_out, tmp_path_factory):
    """A pretraining of 64 steps: enough to beat the per-pixel mean on 40 m crops (the slow tests read it)."""
    run = tmp_path_factory.mktemp("pretrain") / "run"
    cfg = PretrainMapConfig(epochs=4, batch_size=16, val_crops=64, max_crops=256)
    return run, pretrain_map(crops_out, run, cfg, progress=False)


@pytest.fixture(scope="module")
def briefly_pretrained(crops_out, tmp_path_factory):
    """A pretraining of 4 steps: a checkpoint of the form fit reads."""
    run = tmp_path_factory.mktemp("pretrain") / "brief"
    cfg = PretrainMapConfig(epochs=1, batch_size=16, val_crops=16, max_crops=64)
    return run, pretrain_map(crops_out, run, cfg, progress=False)


def test_crops_turned_heading_up_have_the_lane_running_ahead_and_the_car_upright(crops_out):
    crops = open_crops(crops_out)
    assert crops.layers.shape == (400, len(DEFAULT), 64, 64) and set(crops.maps) == {
        "boston-seaport", "singapore-hollandvillage", "singapore-onenorth", "singapore-queenstown"}
    model, centre = get_model(QUICK_MAP), torch.tensor(crops.centre_px)
    r, c = (int(round(x)) for x in crops.centre_px)
    lane, agent = crops.layer_names.index("lane"), crops.layer_names.index(AGENT)

    def lane_ahead_and_aside(turn: float) -> tuple[float, float]:  # 7-10 m ahead, and 7-10 m to the right
        up = as_seen(model, crops.layers, crops.yaw + np.float32(turn), centre).numpy()[:, lane]
        return up[:, r - 30:r - 20, c - 2:c + 3].mean(), up[:, r - 2:r + 3, c + 20:c + 30].mean()

    up = as_seen(model, crops.layers, crops.yaw, centre).numpy()
    assert up[:, lane, r - 1:r + 2, c - 1:c + 2].mean() > 0.8  # on a lane: its centre line, moved up to 1 m
    ahead, aside = lane_ahead_and_aside(0.0)
    ahead_turned, aside_turned = lane_ahead_and_aside(np.pi / 2)  # as if the car drove across its lane
    assert ahead > 0.75 and ahead > aside + 0.15  # the lane runs along the heading
    assert ahead_turned < 0.4 < aside_turned  # and across it a quarter turn off
    rows, cols = np.nonzero(up[:, agent].mean(0) > 0.5)
    assert np.ptp(rows) > 1.8 * np.ptp(cols)  # a car's box, 4.6 m long and 1.9 m wide, heading up


@pytest.mark.slow  # 5 s: three crop runs
def test_same_seed_same_crops_another_seed_others_and_a_rerun_is_up_to_date(synth_root, crops_out, tmp_path):
    other = tmp_path / "other"
    assert cli.capsprep("crops", "--dataroot", synth_root, "--out", other, "--crops", "400").returncode == 0
    a, b = (zarr.open_group(o / "crops" / "map_crops.zarr", mode="r") for o in (crops_out, other))
    assert np.array_equal(a["layers"][:], b["layers"][:]) and np.array_equal(a["origin"][:], b["origin"][:])
    r = cli.capsprep("crops", "--dataroot", synth_root, "--out", other, "--crops", "400")
    assert r.returncode == 0 and "up to date" in r.stdout
    seeded = tmp_path / "seeded"
    r = cli.capsprep("crops", "--dataroot", synth_root, "--out", seeded, "--crops", "400", "--seed", "1")
    assert r.returncode == 0
    c = zarr.open_group(seeded / "crops" / "map_crops.zarr", mode="r")
    assert not np.array_equal(a["origin"][:], c["origin"][:])


def test_another_config_replaces_the_store_only_with_overwrite_and_never_a_folder_not_ours(synth_root, tmp_path):
    out = tmp_path / "out"
    assert cli.capsprep("crops", "--dataroot", synth_root, "--out", out, "--crops", "50").returncode == 0
    store = out / "crops" / "map_crops.zarr"
    before = zarr.open_group(store, mode="r").attrs["store_id"]
    r = cli.capsprep("crops", "--dataroot", synth_root, "--out", out, "--crops", "60")
    assert r.returncode != 0 and "--overwrite" in one_line(r)
    assert zarr.open_group(store, mode="r").attrs["store_id"] == before  # untouched
    r = cli.capsprep("crops", "--dataroot", synth_root, "--out", out, "--crops", "60", "--overwrite")
    assert r.returncode == 0 and zarr.open_group(store, mode="r").attrs["n"] == 60
    mine = tmp_path / "mine"
    (mine / "crops" / "map_crops.zarr").mkdir(parents=True)
    (mine / "crops" / "map_crops.zarr" / "notes.txt").write_text("a user's")
    r = cli.capsprep("crops", "--dataroot", synth_root, "--out", mine, "--crops", "50", "--overwrite")
    assert r.returncode != 0 and "never replaced" in one_line(r)
    assert (mine / "crops" / "map_crops.zarr" / "notes.txt").read_text() == "a user's"
    r = cli.capsprep("crops", "--dataroot", synth_root, "--out", tmp_path / "x", "--maps", "atlantis")
    assert r.returncode != 0 and "unknown map 'atlantis'" in one_line(r)


def test_iou_is_per_layer_and_says_nothing_of_a_layer_no_crop_holds():
    from capsprep.train.engine.pretrain_map import iou

    target = torch.zeros(2, 2, 4, 4)
    target[:, 0, :2] = 1.0  # layer 0: the top half; layer 1: empty everywhere
    logits = torch.full((2, 2, 4, 4), -1.0)
    logits[:, 0, :1] = 1.0  # a quarter predicted, inside the half
    logits[:, 1, 0, 0] = 1.0
    assert iou(logits, target) == [0.5, None]


def test_patch_masks_hide_the_share_asked_for_in_whole_patches():
    m = patch_mask(3, 64, 8, 0.5, torch.Generator().manual_seed(0))
    assert m.shape == (3, 1, 64, 64) and torch.all(m.mean((1, 2, 3)) == 0.5)
    assert torch.equal(m[:, :, ::8, ::8].repeat_interleave(8, 2).repeat_interleave(8, 3), m)
    assert torch.all(patch_mask(2, 64, 8, 0.0, torch.Generator()) == 1)


def test_the_reconstruction_reads_the_crop_and_trains_every_block_of_the_encoder(crops_out):
    crops = open_crops(crops_out)
    torch.manual_seed(0)
    cfg = model_config("quick", crops)  # as pretrain-map builds it
    agent = crops.layer_names.index(AGENT)
    maps = [i for i in range(len(crops.layer_names)) if i != agent]
    model, head = get_model(cfg), MapDecoder(cfg.hidden, len(maps))
    x = as_seen(model, crops.layers[:16], crops.yaw[:16], torch.tensor(crops.centre_px))
    mask = patch_mask(16, 64, 8, 0.5, torch.Generator().manual_seed(0))
    model.train()
    logits = reconstruct(model, head, x, mask, agent)
    torch.nn.functional.binary_cross_entropy_with_logits(logits, x[:, maps]).backward()
    for name, grads in model.encoder.grad_blocks().items():
        assert grads and all(g is not None and g.abs().sum() > 0 for g in grads), name


@pytest.mark.slow
def test_after_pretraining_zeroing_the_crop_moves_its_reconstruction(pretrained, crops_out):
    run, _ = pretrained
    ck, crops = checkpoint.load(run / "best.pt"), open_crops(crops_out)
    cfg = model_config("quick", crops)  # as pretrain-map builds it
    model, head = get_model(cfg), MapDecoder(cfg.hidden, len(ck["pretrain_map"]["head_layers"]))
    model.load_state_dict(ck["model"])
    head.load_state_dict(ck["head"])
    model.eval()
    x = as_seen(model, crops.layers[:16], crops.yaw[:16], torch.tensor(crops.centre_px))
    mask = torch.ones(16, 1, 64, 64)
    with torch.no_grad():
        agent = crops.layer_names.index(AGENT)
        moved = torch.sigmoid(reconstruct(model, head, x, mask, agent)) - torch.sigmoid(
            reconstruct(model, head, torch.zeros_like(x), mask, agent))
    assert moved.abs().mean() > 0.01


@pytest.mark.slow
def test_pretraining_beats_the_per_pixel_mean_and_gains_over_its_epochs(pretrained):
    run, res = pretrained
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    bce = [x["val_bce"] for x in lines]
    assert [x["epoch"] for x in lines] == [1, 2, 3, 4] and min(bce[1:]) < bce[0], bce
    # the code tells the crop's map apart from the average crop's
    assert res["best"]["val_bce_vs_pixel_mean"] < 1.0, res["best"]


def test_a_layer_with_no_pixel_in_the_training_crops_is_read_but_neither_reconstructed_nor_scored(
        briefly_pretrained, crops_out):
    from capsprep.train.engine.pretrain_map import scored_layers

    _, res = briefly_pretrained
    crops = open_crops(crops_out)
    empty = [n for i, n in enumerate(crops.layer_names) if not crops.layers[:, i].any()]
    assert {"lane_divider", "road_divider"} <= set(empty)  # the embedded maps have no dividers
    scored, left_out = scored_layers(crops, np.arange(len(crops.layers)))
    assert left_out == empty and [crops.layer_names[i] for i in scored] == [
        n for n in crops.layer_names if n not in empty and n != AGENT]
    assert set(res["best"]["val_iou"]) == {crops.layer_names[i] for i in scored}
    ck = checkpoint.load(res["path"])
    assert ck["pretrain_map"]["head_layers"] == [crops.layer_names[i] for i in scored]  # the head's outputs
    assert ck["model"]["encoder.final.W"].shape[0] == len(crops.layer_names)  # the encoder still reads all seven


def test_a_pretraining_records_its_crops_and_its_best_epoch(briefly_pretrained, crops_out):
    run, res = briefly_pretrained
    ck = checkpoint.load(run / "best.pt")
    assert ck["pretrain_map"]["store_id"] == open_crops(crops_out).store_id and ck["epoch"] == res["best"]["epoch"] == 1
    assert json.loads((run / "pretrain.json").read_text())["store_id"] == ck["pretrain_map"]["store_id"]
    assert "64 map crops of boston-seaport" in ck["splits"]["train"]
    r = cli.capstrain("summary", "--run-dir", run)
    assert r.returncode == 0 and "map encoder pretrained on 64 map crops of boston-seaport" in r.stdout


def test_fit_init_from_a_pretraining_takes_its_encoder_alone_and_refuses_the_whole_model(briefly_pretrained,
                                                                                        crops_out):
    run, _ = briefly_pretrained
    ck = checkpoint.load(run / "best.pt")
    torch.manual_seed(3)
    cfg = model_config("quick", open_crops(crops_out))  # the model the pretraining saved
    model = get_model(cfg)
    init = {k: v.clone() for k, v in model.state_dict().items()}
    source = open_source(run, "encoder", False)
    apply(source, model, cfg, False)
    copied = set(keys_to_copy(model, "encoder", False))
    assert copied and all(k.startswith("encoder.") for k in copied)
    for k, v in model.state_dict().items():
        assert torch.equal(v, ck["model"][k] if k in copied else init[k]), k
    with pytest.raises(Exception, match="--init-parts encoder"):
        open_source(run, "all", False)
    with pytest.raises(Exception, match="without --keep-standardisation"):  # it holds the init's mean 0, std 1
        open_source(run, "encoder", True)


def test_pretrain_map_refuses_a_run_dir_of_another_kind_in_one_line(crops_out, tmp_path):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "best.pt").write_text("a fit's")
    r = cli.capstrain("pretrain-map", "--crops", crops_out, "--run-dir", tmp_path / "run")
    assert r.returncode != 0 and "another kind" in one_line(r)
    assert (tmp_path / "run" / "best.pt").read_text() == "a fit's"
    r = cli.capstrain("pretrain-map", "--crops", tmp_path / "nothing", "--run-dir", tmp_path / "new")
    assert r.returncode != 0 and "capsprep crops" in one_line(r)



def test_the_crops_arrays_name_their_dimensions_as_their_schema_does(crops_out):
    from capsprep import schemas

    grp = zarr.open_group(crops_out / "crops" / "map_crops.zarr", mode="r")
    for a in schemas.load_doc("crops_store")["arrays"]:
        assert grp[a["name"]].metadata.dimension_names == tuple(a["dimension_names"])
        assert grp[a["name"]].attrs["units"] == a["units"]


def test_pretrain_map_takes_out_as_every_command_does_and_says_when_it_holds_out_fewer_crops(crops_out, tmp_path):
    r = cli.capstrain("pretrain-map", "--out", crops_out, "--run-dir", tmp_path / "run", "--val-crops", "300",
                      "--max-crops", "8", "--epochs", "1", "--batch-size", "8")
    assert r.returncode == 0, r.stderr
    assert "--val-crops 300 of 400 crops: 200 held out (at most half the crops)" in r.stdout
    assert "(200 held out)" in r.stdout


def test_a_pretrain_map_run_is_refused_by_every_command_that_wants_a_trained_predictor(briefly_pretrained, stores,
                                                                                       tmp_path):
    run, _ = briefly_pretrained
    before = sorted(p.name for p in run.iterdir())
    for args in (("eval",), ("predict",), ("fit", "--epochs", "1"), ("fit", "--resume")):
        r = cli.capstrain(*args, "--out", stores, "--run-dir", run, "--device", "cpu")
        assert r.returncode != 0 and "pretrain-map run" in one_line(r), (args, r.stderr)
    assert sorted(p.name for p in run.iterdir() if p.name != ".locks") == [n for n in before if n != ".locks"]
