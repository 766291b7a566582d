"""The embedded dataset's sensor rig: nuScenes' 12 channels, their calibrations, and a sample_data
record with its own ego pose for every key frame and sweep.

Other nuScenes tools read the ego car from a channel (trajdata takes the ego pose of CAM_FRONT's
key frame) and expect `sample['data']` to hold all twelve channels, so the embedded dataroot has the
real rig. The files are placeholders, one per modality, hard-linked under every filename: a valid
1600 x 900 JPEG, a LIDAR_TOP `.pcd.bin` and a radar `.pcd` (nuScenes' header) of a few points each.
"""

from __future__ import annotations

import math
import os
import struct
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from pyquaternion import Quaternion

from capsprep.pipeline.geometry import quaternion_from_yaw

CAMERA_SIZE = (1600, 900)  # width, height of every nuScenes camera image


@dataclass(frozen=True)
class Channel:
    name: str
    modality: str  # camera | lidar | radar
    translation: tuple[float, float, float]  # in the ego frame (x forward, y left, z up), metres
    yaw_deg: float  # where it looks, counter-clockwise from forward
    offset_ms: float  # key-frame capture time after the sample's (LIDAR_TOP's) timestamp
    focal: float = 0.0  # cameras only, pixels


# About where nuScenes' Renault Zoe carries them (calibrated_sensor of v1.0-mini, rounded). A camera is
# captured when the spinning lidar sweeps across its field of view, so camera key frames trail the lidar's
# in the order the beam passes them; the radars are not synchronised.
CHANNELS = (
    Channel("CAM_FRONT", "camera", (1.70, 0.02, 1.51), 0.0, 12.0, 1266.4),
    Channel("CAM_FRONT_RIGHT", "camera", (1.55, -0.49, 1.50), -55.0, 20.0, 1260.8),
    Channel("CAM_BACK_RIGHT", "camera", (1.03, -0.48, 1.59), -110.0, 29.0, 1259.5),
    Channel("CAM_BACK", "camera", (0.03, 0.00, 1.58), 180.0, 37.0, 809.2),
    Channel("CAM_BACK_LEFT", "camera", (1.04, 0.48, 1.56), 110.0, 45.0, 1256.7),
    Channel("CAM_FRONT_LEFT", "camera", (1.52, 0.49, 1.51), 55.0, 4.0, 1272.6),
    Channel("RADAR_FRONT", "radar", (3.41, 0.00, 0.50), 0.0, 0.0),
    Channel("RADAR_FRONT_LEFT", "radar", (2.42, 0.80, 0.78), 90.0, 0.0),
    Channel("RADAR_FRONT_RIGHT", "radar", (2.42, -0.80, 0.77), -90.0, 0.0),
    Channel("RADAR_BACK_LEFT", "radar", (-0.56, 0.63, 0.53), 180.0, 0.0),
    Channel("RADAR_BACK_RIGHT", "radar", (-0.56, -0.62, 0.53), 180.0, 0.0),
    Channel("LIDAR_TOP", "lidar", (0.99, 0.00, 1.84), -90.0, 0.0),
)
RADAR_SPREAD_MS = 45.0  # radars fire at their own 13 Hz: a key frame is up to this much after the sample
FILE_SUFFIX = {"camera": ".jpg", "lidar": ".pcd.bin", "radar": ".pcd"}
FILE_FORMAT = {"camera": "jpg", "lidar": "pcd", "radar": "pcd"}
# Camera optical axes (x right, y down, z forward) in the ego frame (x forward, y left, z up).
_CAMERA_AXES = Quaternion(matrix=np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]))


def sensor_rotation(ch: Channel) -> list[float]:
    """The calibrated_sensor rotation (w, x, y, z): a yaw about the ego z axis, then optical axes for cameras."""
    q = Quaternion(axis=[0.0, 0.0, 1.0], angle=math.radians(ch.yaw_deg))
    if ch.modality == "camera":
        q = q * _CAMERA_AXES
    return [round(float(v), 8) for v in q.elements]


def intrinsic(ch: Channel) -> list[list[float]]:
    if ch.modality != "camera":
        return []
    w, h = CAMERA_SIZE
    return [[ch.focal, 0.0, w / 2], [0.0, ch.focal, h / 2], [0.0, 0.0, 1.0]]


def capture_times(sample_us: np.ndarray, sweeps: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Per channel, the capture times (us) of its key frames (shape [n]) and of `sweeps` sweeps between each
    pair of key frames (shape [n - 1, sweeps]), as one array [n + (n - 1) * sweeps] in time order."""
    n = len(sample_us)
    out = {}
    for ch in CHANNELS:
        if ch.modality == "radar":
            off = rng.uniform(0.0, RADAR_SPREAD_MS, size=n)
        else:
            off = ch.offset_ms + rng.uniform(-1.0, 1.0, size=n) * (ch.modality == "camera")
        key = sample_us + np.round(off * 1000).astype(np.int64)
        frac = (np.arange(1, sweeps + 1) / (sweeps + 1))[None, :]
        between = np.round(key[:-1, None] + (key[1:, None] - key[:-1, None]) * frac).astype(np.int64)
        times = np.concatenate([np.stack([key[:-1], *between.T], axis=1).ravel(), key[-1:]]) if n > 1 else key
        out[ch.name] = times
    return out


def placeholders(root: Path) -> dict[str, Path]:
    """Write the three placeholder files once; every sample_data filename is a hard link to one of them."""
    d = root / "samples" / ".placeholder"
    d.mkdir(parents=True, exist_ok=True)
    w, h = CAMERA_SIZE
    ok, jpg = cv2.imencode(".jpg", np.full((h, w, 3), 96, np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 5])
    assert ok
    (d / "camera.jpg").write_bytes(jpg.tobytes())
    # LIDAR_TOP .pcd.bin: float32 x, y, z, intensity, ring index; a ring of ground points around the car.
    a = np.linspace(0.0, 2 * math.pi, 64, endpoint=False)
    pts = np.stack([8 * np.cos(a), 8 * np.sin(a), np.full_like(a, -1.8), np.full_like(a, 10.0), np.zeros_like(a)], 1)
    (d / "lidar.pcd.bin").write_bytes(pts.astype("<f4").tobytes())
    # The header and binary layout RadarPointCloud.from_file parses: four returns ahead, valid and static.
    header = ["# .PCD v0.7 - Point Cloud Data file format", "VERSION 0.7",
              "FIELDS x y z dyn_prop id rcs vx vy vx_comp vy_comp is_quality_valid ambig_state x_rms y_rms "
              "invalid_state pdh0 vx_rms vy_rms", "SIZE 4 4 4 1 2 4 4 4 4 4 1 1 1 1 1 1 1 1",
              "TYPE F F F I I F F F F F I I I I I I I I", "COUNT" + " 1" * 18, "WIDTH 4", "HEIGHT 1",
              "VIEWPOINT 0 0 0 1 0 0 0", "POINTS 4", "DATA binary"]
    returns = b"".join(struct.pack("<fffbhfffffbbbbbbbb", 10.0 * (i + 1), 0.0, 0.0, 1, i, 5.0, 0.0, 0.0, 0.0, 0.0,
                                   1, 3, 0, 0, 0, 1, 0, 0) for i in range(4))
    # (the devkit reads a point only when a byte follows it, hence the trailing newline)
    (d / "radar.pcd").write_bytes(("\n".join(header) + "\n").encode() + returns + b"\n")
    return {"camera": d / "camera.jpg", "lidar": d / "lidar.pcd.bin", "radar": d / "radar.pcd"}


def link(src: Path, dst: Path) -> None:
    """A hard link (one inode for thousands of names); a copy where the file system has none."""
    try:
        os.link(src, dst)
    except OSError:
        dst.write_bytes(src.read_bytes())


def sensor_records(tok) -> list[dict]:
    return [{"token": tok(), "channel": ch.name, "modality": ch.modality} for ch in CHANNELS]


def scene_records(t: dict[str, list], tok, sensors: list[dict], logfile: str, sample_tokens: list[str],
                  sample_us: np.ndarray, pose_at, sweeps: int, rng: np.random.Generator) -> list[tuple[str, str]]:
    """Append one scene's calibrated_sensor, sample_data and ego_pose records to the tables `t`.

    pose_at(timestamps_us) -> (xy [n, 2], yaw [n]) is the ego car's pose. Each sample_data has its own ego
    pose under the same token, as in nuScenes. A sweep belongs to the key frame nearest in time (as in
    nuScenes: devkit issue #995). Returns the
    (filename, modality) of every record, for the placeholder files."""
    files = []
    n = len(sample_us)
    for ch, sensor, times in zip(CHANNELS, sensors, capture_times(sample_us, sweeps, rng).values()):
        cs = tok()
        t["calibrated_sensor"].append({"token": cs, "sensor_token": sensor["token"],
                                       "translation": list(ch.translation), "rotation": sensor_rotation(ch),
                                       "camera_intrinsic": intrinsic(ch)})
        tokens = [tok() for _ in times]
        xy, yaw = pose_at(times)
        w, h = CAMERA_SIZE if ch.modality == "camera" else (0, 0)
        for i, (token, ts) in enumerate(zip(tokens, times)):
            key = i % (sweeps + 1) == 0
            folder = "samples" if key else "sweeps"
            name = f"{folder}/{ch.name}/{logfile}__{ch.name}__{int(ts)}{FILE_SUFFIX[ch.modality]}"
            files.append((name, ch.modality))
            t["ego_pose"].append({"token": token, "timestamp": int(ts),
                                  "rotation": quaternion_from_yaw(float(yaw[i])),
                                  "translation": [round(float(xy[i, 0]), 3), round(float(xy[i, 1]), 3), 0.0]})
            t["sample_data"].append({
                "token": token, "sample_token": sample_tokens[min(int(i / (sweeps + 1) + 0.5), n - 1)],
                "ego_pose_token": token, "calibrated_sensor_token": cs, "timestamp": int(ts),
                "fileformat": FILE_FORMAT[ch.modality], "is_key_frame": key, "height": h, "width": w,
                "filename": name, "prev": tokens[i - 1] if i > 0 else "",
                "next": tokens[i + 1] if i + 1 < len(tokens) else ""})
    return files
