"""The embedded dataroot is a drop-in nuScenes for other tools: nuScenes' 12-channel rig with key frames,
sweeps and an ego pose each, placeholder files the devkit reads, and four maps that all have lanes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from nuscenes import NuScenes
from nuscenes.map_expansion.map_api import NuScenesMap
from nuscenes.utils.data_classes import LidarPointCloud, RadarPointCloud

from capsprep.pipeline.devkit import door
from capsprep.pipeline.synth.sensors import CHANNELS

CHANNEL_NAMES = {"CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT",
                 "RADAR_FRONT", "RADAR_FRONT_LEFT", "RADAR_FRONT_RIGHT", "RADAR_BACK_LEFT", "RADAR_BACK_RIGHT",
                 "LIDAR_TOP"}


@pytest.fixture(scope="module")
def full(tiny_root):
    return NuScenes("v1.0-trainval", str(tiny_root), verbose=False)


def test_the_rig_is_nuscenes_twelve_channels(full):
    assert {c.name for c in CHANNELS} == CHANNEL_NAMES
    assert {s["channel"] for s in full.sensor} == CHANNEL_NAMES
    assert {s["modality"] for s in full.sensor} == {"camera", "radar", "lidar"}
    for sample in full.sample:
        assert set(sample["data"]) == CHANNEL_NAMES


def test_every_key_frame_has_its_own_ego_pose_at_the_ego_cars_place(full):
    for sample in full.sample[:20]:
        lidar = full.get("sample_data", sample["data"]["LIDAR_TOP"])
        assert lidar["timestamp"] == sample["timestamp"] and lidar["is_key_frame"]
        cam = full.get("sample_data", sample["data"]["CAM_FRONT"])
        pose_l, pose_c = full.get("ego_pose", lidar["ego_pose_token"]), full.get("ego_pose", cam["ego_pose_token"])
        assert 0 < cam["timestamp"] - lidar["timestamp"] < 50_000  # the camera fires as the lidar passes it
        assert pose_c["timestamp"] == cam["timestamp"]
        # 12 ms apart on one car: close, not equal unless it stands still
        assert np.linalg.norm(np.subtract(pose_l["translation"], pose_c["translation"])) < 1.0


def test_sweeps_chain_between_key_frames_in_time_order(full):
    sd = full.get("sample_data", full.sample[3]["data"]["RADAR_FRONT"])
    chain = []
    while sd["prev"]:
        sd = full.get("sample_data", sd["prev"])
    while True:
        chain.append(sd)
        if not sd["next"]:
            break
        sd = full.get("sample_data", sd["next"])
    stamps = [s["timestamp"] for s in chain]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
    keys = [s["is_key_frame"] for s in chain]
    assert sum(keys) == len(full.sample) // 3 and not all(keys)  # one scene's key frames, sweeps between
    assert all(s["filename"].startswith("sweeps/" if not s["is_key_frame"] else "samples/") for s in chain)


def test_the_placeholder_files_are_what_the_devkit_reads(full, tiny_root):
    s = full.sample[0]
    lidar = LidarPointCloud.from_file(full.get_sample_data_path(s["data"]["LIDAR_TOP"]))
    radar = RadarPointCloud.from_file(full.get_sample_data_path(s["data"]["RADAR_FRONT"]))
    assert lidar.points.shape[0] == 4 and lidar.points.shape[1] > 0 and radar.points.shape[0] == 18
    _, boxes, k = full.get_sample_data(s["data"]["CAM_FRONT"])
    assert k.shape == (3, 3) and (tiny_root / full.get("sample_data", s["data"]["CAM_FRONT"])["filename"]).is_file()


def test_every_map_file_is_a_usable_map_with_lanes(tiny_root):
    for name in door.MAP_NAMES:
        m = NuScenesMap(str(tiny_root), name)
        assert len(m.lane) > 0 and len(m.lane_connector) > 0 and len(m.drivable_area) > 0, name
        lane = m.lane[0]["token"]
        assert len(m.discretize_lanes([lane], 0.5)[lane]) > 2  # arclines there, as trajdata reads them


def test_stages_load_the_devkit_without_the_sensor_tables(tiny_root, full):
    lean = door.open_nuscenes(tiny_root, "v1.0-trainval")
    assert lean.sample_data == [] and lean.ego_pose == []
    assert len(lean.sample_annotation) == len(full.sample_annotation) and lean.sample[0]["anns"]
    assert door.open_nuscenes(tiny_root, "v1.0-trainval") is lean  # once per process


def test_the_tables_are_parsed_largest_first_and_are_the_tables_the_devkit_parses(tiny_root, full, monkeypatch):
    """json.load holds a table's text beside its records: the largest table's text must not come on top of
    every other table (it was every stage's memory peak beyond the tables)."""
    import json

    import nuscenes.nuscenes

    parsed, load = [], json.load

    def spy(f, *args, **kwargs):
        parsed.append(Path(f.name).stem)
        return load(f, *args, **kwargs)

    monkeypatch.setattr(nuscenes.nuscenes.json, "load", spy)
    door._OPENED.clear()
    lean = door.open_nuscenes(tiny_root, "v1.0-trainval")
    sizes = [(tiny_root / "v1.0-trainval" / f"{t}.json").stat().st_size for t in parsed]
    assert sizes == sorted(sizes, reverse=True) and parsed[0] == "sample_annotation"
    assert not set(parsed) & set(door.SENSOR_TABLES)
    for table in ("sample_annotation", "instance", "scene", "log", "category"):
        assert getattr(lean, table) == getattr(full, table), table
    drop_data = [{k: v for k, v in s.items() if k != "data"} for s in full.sample]  # the sensors' index of each
    assert [{k: v for k, v in s.items() if k != "data"} for s in lean.sample] == drop_data
    assert lean.get("sample", lean.sample[0]["token"]) == lean.sample[0]  # the devkit's own index built on them
