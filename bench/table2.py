"""Benchmarks for Table II's inputs: the raster stage against the devkit's per-sample loop, and the
trajectory-set builder on 32k futures against the textbook (eager, full-matrix) greedy."""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from capsprep.pipeline.config import InputRepresentationConfig

from .record import emit

SHARDS = 2  # of 64 samples: the stage's rate is steady after one shard per worker


def _stage(dataroot: Path, out: Path, split: str, cfg: InputRepresentationConfig, workers: int) -> tuple[int, float]:
    from capsprep.pipeline.stages.input_representation import run_input_representation

    tmp = Path(tempfile.mkdtemp(prefix="capsprep-raster-"))
    try:
        (tmp / "render").symlink_to(Path(out).resolve() / "render")
        (tmp / "dataset.json").write_bytes((Path(out) / "dataset.json").read_bytes())
        run_input_representation(dataroot, "v1.0-trainval", tmp, split, cfg, workers=1, limit_shards=0,
                                 progress=False)  # warm
        t0 = time.perf_counter()
        res = run_input_representation(dataroot, "v1.0-trainval", tmp, split, cfg, workers=workers,
                                       limit_shards=SHARDS * workers, progress=False)
        return res["written"], time.perf_counter() - t0
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _devkit_loop(dataroot: Path, cfg: InputRepresentationConfig, rows) -> float:
    """samples/s of the devkit as it is: its InputRepresentation built its way (all four maps, no memo)."""
    from nuscenes.prediction import PredictHelper
    from nuscenes.prediction.input_representation.agents import AgentBoxesWithFadedHistory
    from nuscenes.prediction.input_representation.combinators import Rasterizer
    from nuscenes.prediction.input_representation.interface import InputRepresentation
    from nuscenes.prediction.input_representation.static_layers import StaticLayerRasterizer

    from capsprep.pipeline.devkit import door

    helper = PredictHelper(door.open_nuscenes(dataroot, "v1.0-trainval"))
    rep = InputRepresentation(StaticLayerRasterizer(helper, resolution=cfg.resolution),
                              AgentBoxesWithFadedHistory(helper, cfg.seconds_of_history, resolution=cfg.resolution),
                              Rasterizer())
    t0 = time.perf_counter()
    for r in rows.itertuples():
        rep.make_input_representation(r.instance_token, r.sample_token)
    return len(rows) / (time.perf_counter() - t0)


def raster_stage(dataroot: Path, out: Path, split: str = "train_val") -> None:
    from capsprep.pipeline.store.readers import open_store

    _, index = open_store(out, split)
    for res in (0.5, 0.1):
        cfg = InputRepresentationConfig(resolution=res)
        ref = _devkit_loop(dataroot, cfg, index.iloc[:64])
        rates = {w: (lambda n_t: n_t[0] / n_t[1])(_stage(dataroot, out, split, cfg, w)) for w in (1, 2)}
        emit(f"raster stage  {res} m/px ({int(50 / res)} px) | devkit make_input_representation loop {ref:5.1f} "
              f"samples/s | stage 1 worker {rates[1]:5.1f} ({rates[1] / ref:.2f}x) | 2 workers {rates[2]:5.1f} "
              f"samples/s ({rates[2] / ref:.2f}x)")


def kinematic_futures(n: int, seed: int = 0) -> np.ndarray:
    """n agent-frame futures [n, 12, 2] of a unicycle: speeds 0-20 m/s (30 % parked), yaw rates, accelerations."""
    rng = np.random.default_rng(seed)
    v = rng.uniform(0, 20, n)
    v[rng.random(n) < 0.3] = 0
    t = np.arange(1, 13) * 0.5
    heading = np.pi / 2 + rng.normal(0, 0.15, n)[:, None] * t
    speed = np.clip(v[:, None] + rng.normal(0, 1, n)[:, None] * t, 0, None)
    xy = np.cumsum(np.stack([speed * np.cos(heading), speed * np.sin(heading)], -1) * 0.5, 1)
    return xy + rng.normal(0, 0.1, xy.shape)


def _eager(futures: np.ndarray, eps: float) -> int:
    d = np.sqrt(((futures[:, None] - futures[None]) ** 2).sum(-1)).max(-1)
    cover, uncovered, k = d <= eps, np.ones(len(futures), bool), 0
    while uncovered.any():
        i = int((cover & uncovered).sum(1).argmax())
        uncovered &= ~cover[i]
        k += 1
    return k


def trajectory_sets() -> None:
    from capsprep.pipeline.stages.trajectory_sets import coverage, greedy_cover

    small = kinematic_futures(3000, seed=1)
    t0 = time.perf_counter()
    k_ref = _eager(small, 2.0)
    ref = time.perf_counter() - t0
    t0 = time.perf_counter()
    k = len(greedy_cover(small, 2.0))
    ours = time.perf_counter() - t0
    emit(f"set cover     3k futures, eps 2 | eager full-matrix greedy {ref:.1f} s ({k_ref}) | ours {ours:.2f} s "
          f"({k}) | ratio {ref / ours:.0f}x")
    futures = kinematic_futures(32_000)
    for eps in (8.0, 4.0, 2.0):
        t0 = time.perf_counter()
        members = greedy_cover(futures, eps)
        dt = time.perf_counter() - t0
        worst = coverage(futures[::16], futures[members]).max()
        emit(f"set cover     32k futures, eps {eps:g} | {len(members):>5} trajectories in {dt:5.1f} s | "
              f"farthest future {worst:.2f} m (<= eps) (target: minutes, not hours)")


def run(dataroot: Path, out: Path) -> None:
    raster_stage(dataroot, out)
    trajectory_sets()
