"""The embedded dataset is real nuScenes format: the devkit loads it and its tools run on it."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
from nuscenes.eval.prediction.splits import get_prediction_challenge_split
from nuscenes.prediction.models.physics import ConstantVelocityHeading, PhysicsOracle

from capsprep.pipeline.config import SPLITS, SynthConfig
from capsprep.pipeline.synth import write_dataroot
from capsprep.pipeline.synth.roads import build_network, default_specs

from .cli import capsprep
from .conftest import SMALL, location_of

TABLES = ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map", "sample",
          "sample_annotation", "sample_data", "scene", "sensor", "visibility")


def test_all_thirteen_tables_are_written_and_loaded(synth_root, nusc):
    for t in TABLES:
        assert (synth_root / "v1.0-trainval" / f"{t}.json").exists()
    assert len(nusc.scene) == SMALL.scenes
    assert all(s["nbr_samples"] == 40 for s in nusc.scene)


def test_samples_are_2hz_with_microsecond_timestamps(nusc):
    scene = nusc.scene[0]
    tok, stamps = scene["first_sample_token"], []
    while tok:
        s = nusc.get("sample", tok)
        stamps.append(s["timestamp"])
        tok = s["next"]
    dt = np.diff(stamps) / 1e6
    assert len(stamps) == 40 and np.all(np.abs(dt - 0.5) < 0.02)
    assert stamps[0] > 1.5e15  # microseconds since the epoch, 2018


def test_every_split_has_entries_even_in_a_20_scene_dataroot(synth_root):
    counts = {s: len(get_prediction_challenge_split(s, str(synth_root))) for s in SPLITS}
    assert all(n > 0 for n in counts.values()), counts


@pytest.mark.slow
def test_the_default_dataroot_has_every_split_and_at_least_3000_entries(full_root):
    counts = {s: len(get_prediction_challenge_split(s, str(full_root))) for s in SPLITS}
    assert all(n > 0 for n in counts.values()), counts
    assert counts["train"] + counts["train_val"] + counts["val"] >= 3000
    assert SynthConfig().scenes == 60  # what `capsprep synth` writes by default


def test_train_train_val_and_val_use_disjoint_scenes(synth_root, nusc):
    scenes = {}
    for s in ("train", "train_val", "val"):
        scenes[s] = {nusc.get("sample", e.split("_")[1])["scene_token"]
                     for e in get_prediction_challenge_split(s, str(synth_root))}
    assert not scenes["train"] & scenes["train_val"]
    assert not scenes["train"] & scenes["val"]
    assert not scenes["train_val"] & scenes["val"]


def test_every_entry_is_a_vehicle_with_2s_past_and_6s_future(synth_root, nusc, helper):
    for split in ("val", "mini_val", "train_val"):
        for entry in get_prediction_challenge_split(split, str(synth_root)):
            inst, sample = entry.split("_")
            assert len(helper.get_past_for_agent(inst, sample, 2, in_agent_frame=False)) == 4
            assert len(helper.get_future_for_agent(inst, sample, 6, in_agent_frame=False)) == 12
            ann = helper.get_sample_annotation(inst, sample)
            assert ann["category_name"].startswith("vehicle.")


def _speeds(helper, root, split: str, step: int = 1) -> np.ndarray:
    entries = get_prediction_challenge_split(split, str(root))[::step]
    return np.array([helper.get_velocity_for_agent(*e.split("_")) for e in entries])


def test_vehicles_drive_at_realistic_speeds(synth_root, helper):
    speeds = _speeds(helper, synth_root, "train")
    assert np.nanmax(speeds) <= 16.0 and np.nanmin(speeds) >= 0.0
    assert np.nanmean(speeds < 0.5) > 0.01  # some wait at stop lines
    assert np.nanmean(speeds > 8.0) > 0.1


@pytest.mark.slow
def test_the_fastest_cars_of_the_default_dataroot_exceed_12_m_s(full_root):
    # 20 scenes top out near 11 m/s (desired speeds reach 14.5 m/s on the longer straights)
    from nuscenes import NuScenes
    from nuscenes.prediction import PredictHelper

    helper = PredictHelper(NuScenes(version="v1.0-trainval", dataroot=str(full_root), verbose=False))
    speeds = _speeds(helper, full_root, "train", step=5)
    assert np.nanmax(speeds) > 12.0 and np.nanmax(speeds) <= 16.0


def test_map_mask_around_vehicles_is_mostly_drivable_with_a_broken_share(synth_root, nusc, helper, maps):
    empty = 0
    entries = get_prediction_challenge_split("val", str(synth_root))
    for entry in entries:
        inst, sample = entry.split("_")
        x, y = helper.get_sample_annotation(inst, sample)["translation"][:2]
        mask = maps[location_of(nusc, sample)].get_map_mask((x, y, 20, 20), 0, ["drivable_area"], (60, 60))
        empty += mask.sum() == 0
    assert 0 < empty < 0.1 * len(entries)


def test_physics_baselines_of_the_devkit_run_on_entries(synth_root, helper):
    entries = get_prediction_challenge_split("mini_val", str(synth_root))[:20]
    for model in (ConstantVelocityHeading(6, helper), PhysicsOracle(6, helper)):
        for entry in entries:
            pred = model(entry)
            assert pred.prediction.shape == (1, 12, 2) and np.isfinite(pred.prediction).all()


def test_map_has_junction_turns_and_curves_of_several_radii():
    net = build_network(default_specs()[0])
    turns = {ln.turn for ln in net.lanes if ln.kind == "connector"}
    assert turns == {"straight", "near", "far"}
    radii = {round(ln.arc["radius"]) for ln in net.lanes if ln.kind == "curve"}
    assert len(radii) >= 4
    for layer in ("road_segment", "lane", "lane_connector", "walkway", "ped_crossing", "stop_line", "carpark_area"):
        assert net.layers[layer], layer
        assert all(p.is_valid for p, _ in net.layers[layer])
    assert any(len(p.interiors) for p, _ in net.layers["walkway"])  # walkways with holes


def _digest(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


@pytest.mark.dataset
def test_same_seed_gives_the_same_bytes_and_another_seed_differs(tmp_path):
    digests = []
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        (tmp_path / name).mkdir()
        write_dataroot(tmp_path / name, SynthConfig(seed=seed, scenes=1))
        digests.append(_digest(tmp_path / name))
    assert digests[0] == digests[1] != digests[2]


@pytest.mark.parametrize("overwrite", [[], ["--overwrite"]])
def test_synth_refuses_a_non_empty_folder_it_did_not_write(tmp_path, overwrite):
    (tmp_path / "keep.txt").write_text("mine")
    r = capsprep("synth", str(tmp_path), "--scenes", "3", *overwrite)
    assert r.returncode != 0
    assert "did not write" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert (tmp_path / "keep.txt").read_text() == "mine"


@pytest.mark.parametrize("args", [["synth", "--scenes", "banana"], ["synth", "--seed", "-1"], ["frobnicate"]])
def test_nonsense_arguments_give_one_clear_line(args):
    r = capsprep(*args)
    assert r.returncode != 0
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr


def test_help_lists_the_stages():
    r = capsprep("--help")
    assert r.returncode == 0 and "synth" in r.stdout


@pytest.mark.slow
@pytest.mark.dataset
def test_city_sized_map_has_thousands_of_lane_records(tmp_path):
    import json

    write_dataroot(tmp_path, SynthConfig(scenes=3, city=True))
    m = json.loads((tmp_path / "maps" / "expansion" / "boston-seaport.json").read_text())
    assert len(m["lane"]) + len(m["lane_connector"]) > 5000


def test_the_full_preset_takes_every_trainval_scene_in_nuscenes_split_sizes():
    from collections import Counter

    from nuscenes.utils.splits import create_splits_scenes

    from capsprep.pipeline.synth.dataroot import scene_names, split_of

    names = scene_names(SynthConfig.FULL_SCENES)
    splits = create_splits_scenes()
    assert sorted(names) == sorted(splits["train"] + splits["val"])
    per_split = Counter(s for n in names for s in split_of(n) if s in ("train", "train_val", "val"))
    assert per_split == {"train": 500, "train_val": 200, "val": 150}


def test_four_cities_drive_about_half_of_the_scenes_in_boston_as_trainval_does():
    from collections import Counter

    from capsprep.pipeline.synth.dataroot import _log_of

    locs = Counter(_log_of(i, 4, True) // 2 for i in range(SynthConfig.FULL_SCENES))
    assert locs[0] / SynthConfig.FULL_SCENES == pytest.approx(0.5, abs=0.01) and set(locs) == {0, 1, 2, 3}
    assert [_log_of(i, 2, False) for i in range(4)] == [0, 2, 1, 3]  # the embedded default, as before


@pytest.mark.slow
@pytest.mark.dataset
def test_the_full_preset_maps_are_city_sized_like_the_real_ones(tmp_path):
    """Every map of --full has thousands of lane records and a 40-85 MB map-expansion file (real: 50-150 MB)."""
    import json

    write_dataroot(tmp_path, SynthConfig(scenes=3, city=True, four_cities=True))
    for name in ("boston-seaport", "singapore-onenorth", "singapore-queenstown", "singapore-hollandvillage"):
        path = tmp_path / "maps" / "expansion" / f"{name}.json"
        m = json.loads(path.read_text())
        assert len(m["lane"]) + len(m["lane_connector"]) > 2500, name
        assert 40e6 < path.stat().st_size < 90e6, name
    logs = json.loads((tmp_path / "v1.0-trainval" / "log.json").read_text())
    assert len({lg["location"] for lg in logs}) == 4 and len({lg["date_captured"] for lg in logs}) == 4


# --- junction scenes (the default): futures that turn as often as real traffic's --------------------------------------

def test_around_a_junction_every_car_starts_within_its_radius_and_no_junctions_is_drawn_as_before():
    from capsprep.pipeline.synth import traffic

    net = build_network(default_specs()[0])
    junction = next(ln for ln in net.lanes if ln.kind == "connector").points.mean(axis=0)
    cars = traffic._spawn_cars(net, np.random.default_rng(0), 22, junction, junction=True)
    assert len(cars) == 22
    for car in cars:
        x, y, _ = net.lanes[car.lane].pose_at(car.s)
        assert np.hypot(float(x) - junction[0], float(y) - junction[1]) < traffic.JUNCTION_RADIUS
        assert car.turn_weight == traffic.JUNCTION_TURN_WEIGHT
    # --no-junctions spends the generator's draws as it always has: the earlier embedded data's bytes stay
    a = traffic._spawn_cars(net, np.random.default_rng(1), 22, junction)
    assert {c.turn_weight for c in a} == {0.35}


def test_at_a_junction_a_junction_car_turns_as_often_as_its_weight_says():
    from capsprep.pipeline.synth import traffic

    net = build_network(default_specs()[0])
    # a lane into a junction goes straight or turns (the near lane near, the far lane far)
    lane = next(ln for ln in net.lanes if len(ln.successors) == 2)
    rng = np.random.default_rng(0)
    for weight in (0.35, traffic.JUNCTION_TURN_WEIGHT):
        picks = [net.lanes[traffic._choose_successor(net, lane, rng, weight)].turn for _ in range(3000)]
        turned = np.mean([p != "straight" for p in picks])
        assert turned == pytest.approx(weight / (0.6 + weight), abs=0.03)


@pytest.mark.dataset
def test_junction_scenes_are_deterministic_per_seed_and_loaded_by_the_devkit(tmp_path):
    from nuscenes import NuScenes

    digests = []
    for name in ("a", "b"):
        (tmp_path / name).mkdir()
        write_dataroot(tmp_path / name, SynthConfig(seed=3, scenes=3))
        digests.append(_digest(tmp_path / name))
    (tmp_path / "straights").mkdir()
    write_dataroot(tmp_path / "straights", SynthConfig(seed=3, scenes=3, junctions=False))
    assert SynthConfig().junctions and digests[0] == digests[1] != _digest(tmp_path / "straights")
    nusc = NuScenes("v1.0-trainval", str(tmp_path / "a"), verbose=False)
    assert len(nusc.scene) == 3 and get_prediction_challenge_split("train", str(tmp_path / "a"))
