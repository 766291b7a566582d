"""Benchmark: map layers per chunk and the render stage, each against a reference in the same run.

- map layers (the default's, per chunk): crops of the cached map raster (`map_cache.py`, the default) and the
  polygon path (STRtree + fillPoly, `--map-source polygons`), against the devkit's `get_map_mask`
  for the same chunks, with each layer's IoU against `get_map_mask`; on the embedded maps and on a
  city-sized map (thousands of lanes);
- the cache's build time per map;
- the render stage on 1 and 2 workers, raster against polygons;
- the devkit's InputRepresentation per sample, against the whole stage.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from capsprep.pipeline.config import RenderConfig
from capsprep.pipeline.devkit import door
from capsprep.pipeline.maps import map_cache
from capsprep.pipeline.maps.mapindex import build_map_index
from capsprep.pipeline.maps.raster import crop_chunk, render_chunk

from .record import emit

LAYERS = RenderConfig().map_layers


def _time(fn, centres, repeat: int = 3) -> float:
    """Best of `repeat` passes, seconds per chunk."""
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        for c in centres:
            fn((float(c[0]), float(c[1])))
        best = min(best, (time.perf_counter() - t0) / len(centres))
    return best


def _map_layers(dataroot: Path, out: Path, name: str, centres: np.ndarray, label: str) -> dict:
    nmap = door.open_map(dataroot, name)
    t0 = time.perf_counter()
    mr = map_cache.open_map_raster(dataroot, out, name, LAYERS, 3.0, progress=False)
    build = time.perf_counter() - t0
    mi = build_map_index(nmap, LAYERS)
    cold = _time(lambda c: crop_chunk(mr.pixels, mr.lattice, c, 10.0), centres, repeat=1)  # tiles decoded now
    ours = _time(lambda c: crop_chunk(mr.pixels, mr.lattice, c, 10.0), centres)
    raw = np.asarray(mr.pixels)  # the reference: the same map as one raw in-memory array (the cache before v2)
    ref_raw = _time(lambda c: crop_chunk(raw, mr.lattice, c, 10.0), centres)
    poly = _time(lambda c: render_chunk([mi.query(layer, c, 11.0) for layer in LAYERS], c, 0.0, (0.0, 0.0),
                                        10.0, 3.0, 60), centres[:200], repeat=1)
    n_ref = max(5, min(len(centres), int(3.0 / max(poly * 40, 1e-3))))
    ref = _time(lambda c: nmap.get_map_mask((c[0], c[1], 20, 20), 0, list(LAYERS), (60, 60)), centres[:n_ref], 1)
    inter, union = np.zeros(len(LAYERS)), np.zeros(len(LAYERS))
    for c in centres[:n_ref]:
        c = (float(c[0]), float(c[1]))
        dk = nmap.get_map_mask((c[0], c[1], 20, 20), 0, list(LAYERS), (60, 60))[:, ::-1] > 0
        got = crop_chunk(mr.pixels, mr.lattice, c, 10.0).transpose(2, 0, 1) > 0
        inter += (dk & got).sum(axis=(1, 2))
        union += (dk | got).sum(axis=(1, 2))
    iou = inter / np.maximum(union, 1)
    n_lanes = len(nmap.lane) + len(nmap.lane_connector)
    emit(f"map layers    {label:<26} {n_lanes:>5} lanes | cached raster {ours * 1e3:5.3f} ms/chunk | polygons "
          f"{poly * 1e3:5.2f} ms ({poly / ours:4.1f}x) | get_map_mask {ref * 1e3:7.2f} ms ({ref / ours:6.0f}x; "
          f"target >= 1000x on the city map) | IoU vs get_map_mask "
          + " ".join(f"{layer.split('_')[0]} {v:.3f}" for layer, v in zip(LAYERS, iou)))
    stored = sum(p.stat().st_size for p in mr.pixels.array.store.root.rglob("*") if p.is_file())
    emit(f"map cache     {label:<26} {mr.lattice.height}x{mr.lattice.width} px x {len(LAYERS)} layers, "
          f"{stored / 1e6:.2f} MB in tiles against {raw.nbytes / 1e6:.0f} MB raw ({raw.nbytes / stored:.0f}x "
          f"smaller) | crop from tiles {ours * 1e3:5.3f} ms (first pass {cold * 1e3:5.3f}) against the raw "
          f"array {ref_raw * 1e3:5.3f} ms: {ours / ref_raw:4.2f}x (target <= 1.2) | built in {build:.1f} s")
    return {"ms": ours * 1e3, "iou": iou}


def _track_centres(dataroot: Path, name: str, n: int) -> np.ndarray:
    """Chunk centres as render meets them: the annotated positions on `name`'s scenes, scene by scene and
    track by track (render draws a shard's samples scene by scene, so its crops stay near each other)."""
    nusc = door.open_nuscenes(dataroot, "v1.0-trainval")
    scenes = {s["token"] for s in nusc.scene if nusc.get("log", s["log_token"])["location"] == name}
    sample = {s["token"]: (s["scene_token"], s["timestamp"]) for s in nusc.sample if s["scene_token"] in scenes}
    anns = sorted((sample[a["sample_token"]][0], a["instance_token"], sample[a["sample_token"]][1],
                   *a["translation"][:2]) for a in nusc.sample_annotation if a["sample_token"] in sample)
    return np.array([a[3:] for a in anns[:n]])


def _random_crops(dataroot: Path, out: Path, name: str, centres: np.ndarray, label: str) -> None:
    """Crops at centres all over the map: each lands on tiles the bounded cache has dropped (its worst case,
    which `capsprep render` does not meet)."""
    mr = map_cache.open_map_raster(dataroot, out, name, LAYERS, 3.0, progress=False)
    ours = _time(lambda c: crop_chunk(mr.pixels, mr.lattice, c, 10.0), centres)
    raw = np.asarray(mr.pixels)
    ref_raw = _time(lambda c: crop_chunk(raw, mr.lattice, c, 10.0), centres)
    emit(f"map cache     {label:<26} random centres all over the map (the tile cache's worst case) | crop from "
         f"tiles {ours * 1e3:5.3f} ms against the raw array {ref_raw * 1e3:5.3f} ms: {ours / ref_raw:5.2f}x")


def _stage(dataroot: Path, out: Path, source: str, workers: int, cache: Path | None) -> tuple[float, int]:
    """Seconds for `capsprep render --split train` (map loading included; the raster cache warm)."""
    from capsprep.pipeline.stages.render import run_render

    tmp = Path(tempfile.mkdtemp(prefix="capsprep-render-"))
    try:
        shutil.copytree(out / "states", tmp / "states")
        if cache is not None and cache.exists():
            shutil.copytree(cache, tmp / "map_cache")
        t0 = time.perf_counter()
        res = run_render(dataroot, tmp, "train", RenderConfig(map_source=source), workers=workers, progress=False)
        return time.perf_counter() - t0, res["samples"]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def run(dataroot: Path, out: Path) -> None:

    from capsprep.pipeline.config import SynthConfig
    from capsprep.pipeline.synth import write_dataroot

    cache_out = Path(tempfile.mkdtemp(prefix="capsprep-cache-"))
    city = Path(tempfile.mkdtemp(prefix="capsprep-city-"))
    try:
        df = pq.read_table(out / "states" / "val.parquet").to_pandas()
        per = []
        for name in sorted(df.map_name.unique()):
            sub = df[df.map_name == name]
            centres = np.concatenate([np.stack(x) for x in sub.past_xy.iloc[:200]])
            per.append(_map_layers(dataroot, cache_out, name, centres, f"embedded {name}"))
        write_dataroot(city, SynthConfig(scenes=3, city=True))
        big = _map_layers(city, cache_out, "boston-seaport", _track_centres(city, "boston-seaport", 1000),
                          "city-sized boston-seaport")
        _random_crops(city, cache_out, "boston-seaport", np.random.default_rng(0).uniform(100, 1750, (1000, 2)),
                      "city-sized boston-seaport")
        small = np.mean([p["ms"] for p in per])
        emit(f"map size      city / embedded per chunk {big['ms'] / small:.2f}x (target <= 1.2x)")

        # The stage, both paths with their maps ready: the polygons indexed in this process (forks
        # inherit them), the raster cache built above (its build time is printed there).
        from capsprep.pipeline.stages.render import load_maps

        load_maps(dataroot, sorted(df.map_name.unique()), RenderConfig(map_source="polygons"), progress=False)
        times = {}
        for source in ("polygons", "raster"):
            for workers in (1, 2):
                times[source, workers], n = _stage(dataroot, out, source, workers,
                                                   cache_out / "map_cache" if source == "raster" else None)
        emit(f"render stage  train {n} samples | polygons 1 worker {n / times['polygons', 1]:6.0f} samples/s, "
              f"2 workers {n / times['polygons', 2]:6.0f} | raster 1 worker {n / times['raster', 1]:6.0f}, "
              f"2 workers {n / times['raster', 2]:6.0f} | raster / polygons on 2 workers "
              f"{times['polygons', 2] / times['raster', 2]:.1f}x (target >= 5x)")
    finally:
        shutil.rmtree(city, ignore_errors=True)
        shutil.rmtree(cache_out, ignore_errors=True)
    _input_representation(dataroot, df, n / times["raster", 1])


def _input_representation(dataroot: Path, df, ours_per_s: float) -> None:
    from nuscenes.prediction import PredictHelper
    from nuscenes.prediction.input_representation.agents import AgentBoxesWithFadedHistory
    from nuscenes.prediction.input_representation.combinators import Rasterizer
    from nuscenes.prediction.input_representation.interface import InputRepresentation
    from nuscenes.prediction.input_representation.static_layers import StaticLayerRasterizer

    helper = PredictHelper(door.open_nuscenes(dataroot, "v1.0-trainval"))
    rep = InputRepresentation(StaticLayerRasterizer(helper), AgentBoxesWithFadedHistory(helper, 2), Rasterizer())
    rows = df.iloc[:10]
    t0 = time.perf_counter()
    for r in rows.itertuples():
        rep.make_input_representation(r.instance_token, r.sample_token)
    ref = (time.perf_counter() - t0) / len(rows)
    emit(f"per sample    InputRepresentation {ref * 1e3:.0f} ms/sample | ours (T=5 chunks, whole stage) "
          f"{1e3 / ours_per_s:.1f} ms/sample | ratio {ref * ours_per_s:.0f}x")
