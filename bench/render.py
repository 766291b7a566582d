"""Benchmark: render (STRtree + fillPoly) against the devkit's get_map_mask for the same chunks.

On the embedded maps and on a city-sized map (thousands of lanes), single process; plus
run_render with 1 and 2 workers, and the devkit's InputRepresentation per sample.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from pipeline import nusc as door
from pipeline.config import RenderConfig
from pipeline.mapindex import build_map_index
from pipeline.raster import render_chunk

LAYERS = RenderConfig().map_layers


def _chunks_ratio(nmap, centres: np.ndarray, label: str) -> dict:
    mi = build_map_index(nmap, LAYERS)
    t0 = time.perf_counter()
    for c in centres:
        c = (float(c[0]), float(c[1]))
        render_chunk([mi.query(layer, c, 11.0) for layer in LAYERS], c, 0.0, (4.5, 1.9), 10.0, 3.0, 64)
    ours = (time.perf_counter() - t0) / len(centres)
    n_ref = max(5, min(len(centres), int(3.0 / max(ours * 40, 1e-3))))
    t0 = time.perf_counter()
    for c in centres[:n_ref]:
        nmap.get_map_mask((float(c[0]), float(c[1]), 20, 20), 0, list(LAYERS), (60, 60))
    ref = (time.perf_counter() - t0) / n_ref
    n_lanes = len(nmap.lane) + len(nmap.lane_connector)
    print(f"render chunk  {label:<28} {n_lanes:>6} lanes | ours {ours * 1e3:6.2f} ms | get_map_mask "
          f"{ref * 1e3:7.2f} ms | ratio {ref / ours:6.1f}x (target >= 50x on the city map)")
    return {"ours_ms": ours * 1e3, "ref_ms": ref * 1e3, "ratio": ref / ours}


def _time_chunks(mi, centres) -> float:
    t0 = time.perf_counter()
    for c in centres:
        c = (float(c[0]), float(c[1]))
        render_chunk([mi.query(layer, c, 11.0) for layer in LAYERS], c, 0.0, (4.5, 1.9), 10.0, 3.0, 64)
    return (time.perf_counter() - t0) / len(centres)


def _size_independence(nmap, centres: np.ndarray) -> None:
    """Same chunks, same local geometry: the whole city map against a crop holding only the polygons
    within 20 m of the chunk centres (all a chunk's query can touch). Equal costs mean the cost
    does not grow with map size."""
    import shapely
    from shapely.geometry import MultiPoint

    from pipeline.mapindex import index_polygons, layer_polygons

    full = {layer: layer_polygons(nmap, layer) for layer in LAYERS}
    sub = centres[:60]
    near = MultiPoint([tuple(c) for c in sub]).buffer(20.0)
    crop = {layer: [p for p in polys if shapely.intersects(p, near)] for layer, polys in full.items()}
    n_full, n_crop = sum(map(len, full.values())), sum(map(len, crop.values()))
    big = index_polygons("full", full, tuple(nmap.canvas_edge))
    small = index_polygons("crop", crop, tuple(nmap.canvas_edge))
    t_big = min(_time_chunks(big, sub) for _ in range(3))
    t_small = min(_time_chunks(small, sub) for _ in range(3))
    print(f"map size      same {len(sub)} chunks | whole city map {n_full} polygons {t_big * 1e3:.2f} ms | crop "
          f"{n_crop} polygons {t_small * 1e3:.2f} ms | ratio {t_big / t_small:.2f} (1.0 = independent of size)")


def run(dataroot: Path, out: Path) -> None:
    import pandas as pd

    from pipeline.config import SynthConfig
    from pipeline.synth import write_dataroot

    df = pd.read_parquet(out / "states" / "val.parquet")
    for name in sorted(df.map_name.unique()):
        sub = df[df.map_name == name]
        centres = np.concatenate([np.stack(x) for x in sub.past_xy.iloc[:200]])
        _chunks_ratio(door.open_map(dataroot, name), centres, f"embedded {name}")

    city = Path(tempfile.mkdtemp(prefix="capsprep-city-"))
    try:
        write_dataroot(city, SynthConfig(scenes=3, city=True))
        nmap = door.open_map(city, "boston-seaport")
        rng = np.random.default_rng(0)
        centres = rng.uniform(100, 1750, size=(300, 2))
        _chunks_ratio(nmap, centres, "city-sized boston-seaport")
        _size_independence(nmap, centres)
    finally:
        shutil.rmtree(city, ignore_errors=True)

    from pipeline.render import run_render

    times = {}
    for workers in (1, 2):
        tmp = Path(tempfile.mkdtemp(prefix="capsprep-render-"))
        try:
            shutil.copytree(out / "states", tmp / "states")
            t0 = time.perf_counter()
            res = run_render(dataroot, tmp, "val", RenderConfig(shard_samples=64), workers=workers, progress=False)
            times[workers] = time.perf_counter() - t0
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    n = res["samples"]
    print(f"render stage  val {n} samples | 1 worker {n / times[1]:6.0f} samples/s | 2 workers "
          f"{n / times[2]:6.0f} samples/s | speed-up {times[1] / times[2]:.2f}x (target >= 1.8x)")

    _input_representation(dataroot, df, n / times[1])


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
    print(f"per sample    InputRepresentation {ref * 1e3:.0f} ms/sample | ours (T=5 chunks, whole stage) "
          f"{1e3 / ours_per_s:.1f} ms/sample | ratio {ref * ours_per_s:.0f}x")
