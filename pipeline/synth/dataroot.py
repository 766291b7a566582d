"""Writes the embedded dataset in nuScenes format: 13 tables, map expansion v1.3, prediction split.

Everything is derived from seeded generators and written with a fixed key order, so one seed
gives the same bytes on every run.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from nuscenes.utils.splits import create_splits_scenes, mini_train, mini_val

from capsprep.pipeline.config import SYNTH_MARKER, SynthConfig
from capsprep.pipeline.devkit.door import MAP_NAMES
from capsprep.pipeline.geometry import quaternion_from_yaw
from capsprep.pipeline.synth import sensors
from capsprep.pipeline.synth.roads import RoadNetwork, build_network, default_specs, lane_polygon, map_only_specs
from capsprep.pipeline.synth.traffic import (
    Track,
    ghost_cars,
    parked_cars,
    sample_track,
    simulate_pedestrians,
    simulate_vehicles,
)

# Like real nuScenes, the embedded dataset is a (small) trainval, whose scenes include the mini ones;
# `mini=True` writes what the v1.0-mini download holds: the 10 mini scenes and nothing else.
VERSION = "v1.0-trainval"
MINI_VERSION = "v1.0-mini"
# Mini scenes ordered so that any first few cover train, train_val, val, mini_train and mini_val.
MINI_ORDER = ("scene-0655", "scene-0061", "scene-0103", "scene-0916", "scene-0757", "scene-1077",
              "scene-0553", "scene-1094", "scene-1100", "scene-0796")
NUM_IN_TRAIN_VAL = 200  # nuscenes.eval.prediction.splits: the first 200 train scenes are train_val
CATEGORIES = ("vehicle.car", "vehicle.truck", "vehicle.bus.rigid", "human.pedestrian.adult")
ATTRIBUTES = ("vehicle.moving", "vehicle.stopped", "vehicle.parked", "pedestrian.moving")
VISIBILITY = (("1", "v0-40"), ("2", "v40-60"), ("3", "v60-80"), ("4", "v80-100"))
SAMPLE_DT_US = 500_000
# 2018-07-18 (Boston), 2018-08-01, 2018-08-27, 2018-09-18 (Singapore): one capture day per location.
LOG_EPOCH_US = (1531883530_449377, 1533151603_547590, 1535385092_648042, 1537295813_662460)
# Where four cities' scenes drive, as v1.0-trainval shares them out (about half in Boston): an index
# into `default_specs(four_cities=True)` for scene k, cycled.
FULL_LOCATIONS = (0, 1, 0, 2, 0, 1, 0, 3)
LOG_DAYS = ("2018-07-18", "2018-08-01", "2018-08-27", "2018-09-18")


class Tokens:
    """32-hex-digit tokens from a seeded generator (never containing '_', as the split needs).

    Drawn in blocks: `rng.bytes(16)` is four uint32 draws, so a block of 4 x BLOCK uint32 draws is the
    same stream (the same tokens, byte for byte) without ~20 us of call overhead per token (100k a map)."""

    BLOCK = 4096

    def __init__(self, seed: list[int]):
        self.rng = np.random.default_rng(seed)
        self._buf, self._i = b"", 0

    def __call__(self) -> str:
        if self._i == len(self._buf):
            self._buf = self.rng.integers(0, 2**32, size=4 * self.BLOCK, dtype=np.uint32).astype("<u4").tobytes()
            self._i = 0
        self._i += 16
        return self._buf[self._i - 16:self._i].hex()


def scene_names(n: int) -> list[str]:
    """Real scene names (the devkit decides a scene's split by its name): mini first, then 3:1:1."""
    splits = create_splits_scenes()
    mini = set(mini_train) | set(mini_val)
    pools = {
        "train": [s for s in splits["train"][NUM_IN_TRAIN_VAL:] if s not in mini],
        "train_val": [s for s in splits["train"][:NUM_IN_TRAIN_VAL] if s not in mini],
        "val": [s for s in splits["val"] if s not in mini],
    }
    names = list(MINI_ORDER[: min(n, len(MINI_ORDER))])
    pattern = ("train", "train", "train_val", "train", "val")
    i = 0
    while len(names) < n:
        pool = pools[pattern[i % len(pattern)]]
        if pool:  # a split whose scenes are all used is passed over: 850 takes every trainval scene
            names.append(pool.pop(0))
        i += 1
    return names


def version_of(cfg: SynthConfig) -> str:
    return MINI_VERSION if cfg.mini else VERSION


def split_of(name: str, mini: bool = False) -> list[str]:
    """The challenge splits scene `name` is in (only the mini ones in a mini dataroot)."""
    splits = create_splits_scenes()
    out = []
    if mini:
        return [s for s, lst in (("mini_train", mini_train), ("mini_val", mini_val)) if name in lst]
    if name in splits["train"][NUM_IN_TRAIN_VAL:]:
        out.append("train")
    if name in splits["train"][:NUM_IN_TRAIN_VAL]:
        out.append("train_val")
    if name in splits["val"]:
        out.append("val")
    out += [s for s, lst in (("mini_train", mini_train), ("mini_val", mini_val)) if name in lst]
    return out


@dataclass
class Tables:
    t: dict[str, list] = field(default_factory=lambda: {name: [] for name in (
        "attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map", "sample",
        "sample_annotation", "sample_data", "scene", "sensor", "visibility")})
    entries: dict[str, list[str]] = field(default_factory=dict)  # scene name -> challenge entries
    files: list[tuple[str, str]] = field(default_factory=list)  # sample_data filename, modality


def _scene(tables: Tables, tok: Tokens, cfg: SynthConfig, idx: int, name: str, log: dict,
           net: RoadNetwork, refs: dict) -> None:
    """One scene: its traffic, key frames, sensor records, annotations and challenge entries."""
    rng = np.random.default_rng([cfg.seed, 1000 + idx])
    n_samples = cfg.samples_per_scene
    ego, tracks = _traffic(net, rng, cfg, duration=(n_samples - 1) * SAMPLE_DT_US / 1e6 + 0.2)
    # 2 Hz key frames; real nuScenes intervals wobble by some milliseconds around 0.5 s.
    start_us = log["_epoch"] + idx * 40_000_000
    jitter = rng.integers(-8000, 8001, size=n_samples)
    jitter[0] = 0
    stamps = start_us + np.arange(n_samples) * SAMPLE_DT_US + jitter
    times = (stamps - start_us) / 1e6
    sample_tokens = _samples(tables, tok, idx, name, log, stamps)
    ego_xy, _ = sample_track(ego, times)
    # The rig draws from its own generators, so the tables above are the same with or without it.
    tables.files += sensors.scene_records(
        tables.t, Tokens([cfg.seed, 3, idx]), refs["sensor"], log["logfile"], sample_tokens, stamps,
        lambda us: sample_track(ego, (us - start_us) / 1e6), cfg.sweeps_per_sample,
        np.random.default_rng([cfg.seed, 3000 + idx]))
    entries: list[str] = []
    for tr in tracks:  # in track order: each draws its instance's and annotations' tokens
        entries += _track_records(tables, tok, cfg, refs, tr, times, ego_xy, sample_tokens)
    tables.entries[name] = entries


def _traffic(net: RoadNetwork, rng: np.random.Generator, cfg: SynthConfig,
             duration: float) -> tuple[Track, list[Track]]:
    """(ego, the other tracks): vehicles, pedestrians, parked cars and now and then a ghost car."""
    n_cars = cfg.city_vehicles_per_scene if cfg.four_cities else cfg.vehicles_per_scene
    vehicles, t_fine = simulate_vehicles(net, rng, n_cars, duration, junctions=cfg.junctions)
    ego = vehicles[0]
    tracks: list[Track] = vehicles[1:]
    tracks += simulate_pedestrians(net, rng, cfg.pedestrians_per_scene, t_fine, ego.xy[0])
    tracks += parked_cars(net, rng, cfg.parked_per_scene, t_fine)
    if cfg.ghost_every > 0 and rng.random() < 1.0 / cfg.ghost_every:
        ghosts = ghost_cars(net, rng, t_fine, ego.xy[0])
        tracks.append(ghosts[int(rng.integers(len(ghosts)))])
    return ego, tracks


def _samples(tables: Tables, tok: Tokens, idx: int, name: str, log: dict, stamps: np.ndarray) -> list[str]:
    """The scene record and its linked key frames; their tokens."""
    n_samples = len(stamps)
    scene_token = tok()
    sample_tokens = [tok() for _ in range(n_samples)]
    for k, st in enumerate(sample_tokens):
        tables.t["sample"].append({
            "token": st, "timestamp": int(stamps[k]),
            "prev": sample_tokens[k - 1] if k > 0 else "",
            "next": sample_tokens[k + 1] if k + 1 < n_samples else "",
            "scene_token": scene_token})
    tables.t["scene"].append({
        "token": scene_token, "log_token": log["token"], "nbr_samples": n_samples,
        "first_sample_token": sample_tokens[0], "last_sample_token": sample_tokens[-1],
        "name": name, "description": f"embedded synthetic scene {idx} on {log['location']}"})
    return sample_tokens


def _track_records(tables: Tables, tok: Tokens, cfg: SynthConfig, refs: dict, tr: Track, times: np.ndarray,
                   ego_xy: np.ndarray, sample_tokens: list[str]) -> list[str]:
    """One track's instance and annotations (where it is near the ego); its challenge entries."""
    n_samples = len(times)
    xy, yaw = sample_track(tr, times)
    dist = np.linalg.norm(xy - ego_xy, axis=1)
    present = np.ones(n_samples, bool) if tr.kind == "ghost" else dist < cfg.annotate_radius
    ks = np.flatnonzero(present)
    if len(ks) == 0:
        return []
    inst_token = tok()
    ann_tokens = [tok() for _ in ks]
    speed = np.linalg.norm(np.gradient(xy, times, axis=0), axis=1)
    for j, k in enumerate(ks):
        attr = tr.attribute
        if tr.kind in ("vehicle", "ghost") and speed[k] < 0.2:
            attr = "vehicle.stopped"
        vis = int(np.clip(4 - dist[k] // 20, 1, 4))
        tables.t["sample_annotation"].append({
            "token": ann_tokens[j], "sample_token": sample_tokens[k], "instance_token": inst_token,
            "visibility_token": str(vis), "attribute_tokens": [refs["attribute"][attr]],
            "translation": [round(float(xy[k, 0]), 3), round(float(xy[k, 1]), 3),
                            round(0.4 + tr.size[2] / 2, 3)],
            "size": list(tr.size), "rotation": quaternion_from_yaw(float(yaw[k])),
            "prev": ann_tokens[j - 1] if j > 0 else "", "next": ann_tokens[j + 1] if j + 1 < len(ks) else "",
            "num_lidar_pts": int(max(1, 4000 / (dist[k] + 5))), "num_radar_pts": int(max(0, 30 - dist[k] / 3))})
    tables.t["instance"].append({
        "token": inst_token, "category_token": refs["category"][tr.category], "nbr_annotations": len(ks),
        "first_annotation_token": ann_tokens[0], "last_annotation_token": ann_tokens[-1]})
    if tr.kind not in ("vehicle", "ghost"):
        return []
    # Challenge entries: 4 past and 12 future annotations without a gap, every k-th sample.
    pres = present.astype(int)
    return [f"{inst_token}_{sample_tokens[k]}" for k in range(4, n_samples - 12)
            if k % cfg.entry_stride == 0 and pres[k - 4:k + 13].all()]


MAP_TABLES = ("polygon", "line", "node", "drivable_area", "road_segment", "road_block", "lane",
              "ped_crossing", "walkway", "stop_line", "carpark_area", "road_divider", "lane_divider",
              "traffic_light", "lane_connector")


@dataclass
class _MapRecords:
    """A map expansion record set being written: geometry goes in as nodes, polygons and lines,
    each drawing its tokens in the order of the calls (so the same network gives the same file)."""

    tok: Tokens
    out: dict

    def node(self, x: float, y: float) -> str:
        t = self.tok()
        self.out["node"].append({"token": t, "x": round(float(x), 4), "y": round(float(y), 4)})
        return t

    def polygon(self, poly) -> str:
        t = self.tok()
        ext = list(poly.exterior.coords)[:-1]
        holes = [{"node_tokens": [self.node(x, y) for x, y in list(r.coords)[:-1]]} for r in poly.interiors]
        self.out["polygon"].append({"token": t, "exterior_node_tokens": [self.node(x, y) for x, y in ext],
                                    "holes": holes})
        return t

    def line(self, points) -> str:
        t = self.tok()
        self.out["line"].append({"token": t, "node_tokens": [self.node(x, y) for x, y in points]})
        return t

    def connect(self, a: str, b: str) -> None:
        self.out["connectivity"].setdefault(a, {"incoming": [], "outgoing": []})["outgoing"].append(b)
        self.out["connectivity"].setdefault(b, {"incoming": [], "outgoing": []})["incoming"].append(a)


def map_json(net: RoadNetwork, tok: Tokens, record_length: float) -> dict:
    """The map expansion v1.3 record set of one network."""
    out: dict = {"version": "1.3", "canvas_edge": [float(net.canvas[0]), float(net.canvas[1])]}
    out.update({key: [] for key in MAP_TABLES})
    out["arcline_path_3"], out["connectivity"] = {}, {}
    rec = _MapRecords(tok, out)
    _area_records(net, rec)
    first_last = {lane.id: _lane_records(lane, rec, record_length, net.spec.lane_width) for lane in net.lanes}
    for lane in net.lanes:
        for s in lane.successors:
            rec.connect(first_last[lane.id][1], first_last[s][0])
    return out


def _area_records(net: RoadNetwork, rec: _MapRecords) -> None:
    """The drivable area, road segments and blocks, crossings, walkways, stop lines and car parks."""
    out, tok = rec.out, rec.tok
    drivable_token = tok()
    parts = list(getattr(net.drivable, "geoms", [net.drivable]))
    out["drivable_area"].append({"token": drivable_token, "polygon_tokens": [rec.polygon(p) for p in parts]})
    segment_tokens = []
    for poly, attrs in net.layers["road_segment"]:
        t = tok()
        segment_tokens.append(t)
        out["road_segment"].append({"token": t, "polygon_token": rec.polygon(poly),
                                    "is_intersection": bool(attrs["is_intersection"]),
                                    "drivable_area_token": drivable_token})
    for poly, _ in net.layers["road_block"]:
        x0, y0, x1, y1 = poly.bounds
        out["road_block"].append({"token": tok(), "polygon_token": rec.polygon(poly),
                                  "from_edge_line_token": rec.line([(x0, y0), (x0, y1)]),
                                  "to_edge_line_token": rec.line([(x1, y0), (x1, y1)]),
                                  "road_segment_token": segment_tokens[0]})
    for layer in ("ped_crossing", "walkway", "stop_line", "carpark_area"):
        for poly, _ in net.layers[layer]:
            record = {"token": tok(), "polygon_token": rec.polygon(poly)}
            if layer == "ped_crossing":
                record["road_segment_token"] = segment_tokens[0]
            elif layer == "stop_line":
                record.update(stop_line_type="STOP_SIGN", ped_crossing_tokens=[], traffic_light_tokens=[],
                              road_block_token="")
            elif layer == "carpark_area":
                record.update(orientation=0.0, road_block_token="")
            out[layer].append(record)


def _lane_records(lane, rec: _MapRecords, record_length: float, w: float) -> tuple[str, str]:
    """One sim lane's lane (or connector) records, linked in order; (first, last) token.

    Straights are cut into records of about `record_length`, like real nuScenes lanes."""
    out = rec.out
    if lane.kind == "straight":
        n = max(1, int(round(lane.length / record_length)))
        cuts = np.linspace(0.0, lane.length, n + 1)
        pieces = []
        for a, b in zip(cuts[:-1], cuts[1:]):
            pts = lane_piece(lane, a, b)
            _, _, ha = lane.pose_at(a)
            _, _, hb = lane.pose_at(b - 1e-6)
            pieces.append((pts, arcline_of(pts, float(ha), float(hb), float(b - a))))
    else:
        _, _, h0 = lane.pose_at(0.0)
        _, _, h1 = lane.pose_at(lane.length)
        pieces = [(lane.points, arcline_of(lane.points, float(h0), float(h1), float(lane.length)))]
    tokens = []
    for pts, arc in pieces:
        t = rec.tok()
        tokens.append(t)
        record = {"token": t, "polygon_token": rec.polygon(lane_polygon(pts, w))}
        if lane.kind == "connector":
            out["lane_connector"].append(record)
        else:
            record.update(lane_type="CAR", from_edge_line_token=rec.line(_edge(pts[0], pts[1], w)),
                          to_edge_line_token=rec.line(_edge(pts[-1], pts[-2], w)),
                          left_lane_divider_segments=[], right_lane_divider_segments=[])
            out["lane"].append(record)
        out["arcline_path_3"][t] = [{k: (round(v, 5) if isinstance(v, float) else
                                         [round(x, 5) for x in v] if isinstance(v, list) else v)
                                     for k, v in arc.items()}]
    for a, b in zip(tokens[:-1], tokens[1:]):
        rec.connect(a, b)
    return tokens[0], tokens[-1]


def lane_piece(lane, a: float, b: float) -> np.ndarray:
    """The centre-line polyline of `lane` between stations a and b."""
    inner = lane.points[(lane.cum > a + 1e-3) & (lane.cum < b - 1e-3)]  # no repeated vertices
    xa, ya, _ = lane.pose_at(a)
    xb, yb, _ = lane.pose_at(b)
    return np.concatenate([[[float(xa), float(ya)]], inner, [[float(xb), float(yb)]]])


def arcline_of(pts: np.ndarray, h0: float, h1: float, length: float) -> dict:
    """An arcline_path_3 record for a lane record: straight, or one arc of its mean curvature."""
    dh = math.remainder(h1 - h0, 2 * math.pi)
    base = {"start_pose": [float(pts[0, 0]), float(pts[0, 1]), h0],
            "end_pose": [float(pts[-1, 0]), float(pts[-1, 1]), h1]}
    if abs(dh) < 1e-4:
        return {**base, "shape": "LSL", "radius": 999.0, "segment_length": [0.0, length, 0.0]}
    return {**base, "shape": "LSL" if dh > 0 else "RSR", "radius": length / abs(dh),
            "segment_length": [length, 0.0, 0.0]}


def _edge(p: np.ndarray, q: np.ndarray, width: float) -> list[tuple[float, float]]:
    """A line across a lane end at p (q is the next point inward)."""
    u = (q - p) / np.linalg.norm(q - p)
    n = np.array([-u[1], u[0]]) * width / 2
    return [tuple(p + n), tuple(p - n)]


def semantic_prior_png(net: RoadNetwork, px_per_m: float = 0.5) -> bytes:
    """The small raster the `map` table points at (the devkit requires the file to exist)."""
    h, w = int(net.canvas[1] * px_per_m), int(net.canvas[0] * px_per_m)
    img = np.zeros((h, w), np.uint8)
    for poly in getattr(net.drivable, "geoms", [net.drivable]):
        ext = (np.asarray(poly.exterior.coords) * px_per_m).round().astype(np.int32)
        cv2.fillPoly(img, [ext], 255)
        for r in poly.interiors:
            cv2.fillPoly(img, [(np.asarray(r.coords) * px_per_m).round().astype(np.int32)], 0)
    ok, buf = cv2.imencode(".png", img[::-1])
    assert ok
    return buf.tobytes()


def _dump(path: Path, obj) -> None:
    path.write_text(json.dumps(obj, separators=(",", ":")))


def write_dataroot(out: Path, cfg: SynthConfig, progress=None) -> dict:
    """Write the whole dataroot into `out` (an empty or new directory). Returns a size summary."""
    tok = Tokens([cfg.seed, 1])
    specs = default_specs(cfg.city, cfg.four_cities)
    nets = {s.name: build_network(s) for s in specs}
    tables = Tables()
    refs = _reference_records(tables, tok, cfg)
    logs = _logs_and_maps(tables, tok, specs)
    names = list(MINI_ORDER) if cfg.mini else scene_names(cfg.scenes)
    for idx, name in enumerate(names):
        log = logs[_log_of(idx, len(specs), cfg.four_cities)]
        _scene(tables, tok, cfg, idx, name, log, nets[log["location"]], refs)
        if progress is not None:
            progress(1)
    nets.update({s.name: build_network(s) for s in map_only_specs() if s.name not in nets})
    _write_files(out, cfg, tables, specs, nets)

    per_split: dict[str, int] = {}
    scenes_per_split: dict[str, int] = {}
    for name in names:
        for sp in split_of(name, cfg.mini):
            per_split[sp] = per_split.get(sp, 0) + len(tables.entries[name])
            scenes_per_split[sp] = scenes_per_split.get(sp, 0) + 1
    return {"version": version_of(cfg), "scenes": len(names), "samples": len(tables.t["sample"]),
            "instances": len(tables.t["instance"]),
            "annotations": len(tables.t["sample_annotation"]), "entries_per_split": per_split,
            "scenes_per_split": scenes_per_split,
            "lanes": {n: len(net.lanes) for n, net in nets.items()}}


def _log_of(idx: int, n_locations: int, four_cities: bool) -> int:
    """Scene idx's log (two per location): locations in turn, or in v1.0-trainval's shares on four cities."""
    cycle = FULL_LOCATIONS if four_cities else tuple(range(n_locations))
    return cycle[idx % len(cycle)] * 2 + (idx // len(cycle)) % 2


def _reference_records(tables: Tables, tok: Tokens, cfg: SynthConfig) -> dict[str, dict]:
    """Categories, attributes, sensors and visibility levels; the tokens the scenes refer to."""
    refs: dict[str, dict] = {"category": {}, "attribute": {}}
    for name in CATEGORIES:
        t = tok()
        refs["category"][name] = t
        tables.t["category"].append({"token": t, "name": name, "description": name.replace(".", " ")})
    for name in ATTRIBUTES:
        t = tok()
        refs["attribute"][name] = t
        tables.t["attribute"].append({"token": t, "name": name, "description": name.replace(".", " ")})
    refs["sensor"] = sensors.sensor_records(Tokens([cfg.seed, 3]))
    tables.t["sensor"] = refs["sensor"]
    for level, desc in VISIBILITY:
        tables.t["visibility"].append({"token": level, "level": desc, "description": f"visibility {desc}"})
    return refs


def _logs_and_maps(tables: Tables, tok: Tokens, specs) -> list[dict]:
    """Two logs per location and the map record of each; the logs, with the epoch their scenes start at."""
    logs = []
    for i, spec in enumerate(specs):
        for j in range(2):
            t = tok()
            day = LOG_DAYS[i]
            log = {"token": t, "logfile": f"n{'008' if i == 0 else '015'}-{day}-synth-{j}",
                   "vehicle": "n008" if i == 0 else "n015", "date_captured": day, "location": spec.name}
            tables.t["log"].append(log)
            logs.append({**log, "_epoch": LOG_EPOCH_US[i] + j * 3_600_000_000})
    for spec in specs:
        map_tok = tok()
        tables.t["map"].append({"token": map_tok, "log_tokens": [lg["token"] for lg in logs
                                                                  if lg["location"] == spec.name],
                                "category": "semantic_prior", "filename": f"maps/{map_tok}.png"})
    return logs


def _write_files(out: Path, cfg: SynthConfig, tables: Tables, specs, nets: dict[str, RoadNetwork]) -> None:
    """The tables, sensor placeholders, semantic priors, map expansion, prediction split and SYNTH.json."""
    version = version_of(cfg)
    (out / version).mkdir(parents=True, exist_ok=True)
    (out / "maps" / "expansion").mkdir(parents=True, exist_ok=True)
    (out / "maps" / "prediction").mkdir(parents=True, exist_ok=True)
    for name, rows in tables.t.items():
        _dump(out / version / f"{name}.json", rows)
    if cfg.sensor_files:
        shared = sensors.placeholders(out)
        for folder in {str(Path(name).parent) for name, _ in tables.files}:
            (out / folder).mkdir(parents=True, exist_ok=True)
        for name, modality in tables.files:
            sensors.link(shared[modality], out / name)
    for rec, spec in zip(tables.t["map"], specs):
        (out / rec["filename"]).write_bytes(semantic_prior_png(nets[spec.name]))
    for i, name in enumerate(MAP_NAMES):
        _dump(out / "maps" / "expansion" / f"{name}.json", map_json(nets[name], Tokens([cfg.seed, 2, i]),
                                                                    cfg.lane_record_length))
    _dump(out / "maps" / "prediction" / "prediction_scenes.json", tables.entries)
    (out / SYNTH_MARKER).write_text(json.dumps({"generator": "capsprep synth", "config": cfg.to_dict()},
                                               indent=2, sort_keys=True))
