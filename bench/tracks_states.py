"""Benchmark: tracks + states (vectorised, ours) against a PredictHelper-per-entry reference loop.

Both start from the same loaded NuScenes tables and produce past/future positions and kinematics
for every challenge entry; printed as entries/s and their ratio (target >= 20x).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from capsprep.pipeline.config import SPLITS, TracksConfig
from capsprep.pipeline.devkit import annindex, door
from capsprep.pipeline.stages.states import state_rows, targets
from capsprep.pipeline.stages.tracks import windows

from .record import emit


def ours(nusc, entries: list[str], cfg: TracksConfig, cache: Path | None = None) -> np.ndarray:
    """Cold (cache=None): build the annotation index from the tables; warm: load it from `cache`."""
    idx = annindex.build(nusc) if cache is None else annindex.AnnotationIndex.load(cache)
    inst, sample = zip(*(e.split("_", 1) for e in entries))
    rows = idx.rows_of(inst, sample)
    w = windows(idx.t_us, idx.xy, idx.inst, rows, cfg)
    pi, fi = w.past_idx, w.future_idx
    s = state_rows(idx.t_us[pi], idx.xy[pi], idx.yaw[pi], w.history_len)
    targets(idx.xy[pi], idx.xy[fi])
    return s


def reference(helper, entries: list[str]) -> None:
    for e in entries:
        i, s = e.split("_")
        helper.get_past_for_agent(i, s, 2, in_agent_frame=False, just_xy=False)
        helper.get_future_for_agent(i, s, 6, in_agent_frame=False)
        helper.get_velocity_for_agent(i, s)
        helper.get_acceleration_for_agent(i, s)
        helper.get_heading_change_rate_for_agent(i, s)


def run(dataroot, version: str = "v1.0-trainval", repeats: int = 3) -> dict:
    from nuscenes.prediction import PredictHelper

    nusc = door.open_nuscenes(dataroot, version)
    helper = PredictHelper(nusc)
    entries = [e for split in SPLITS for e in door.challenge_entries(split, dataroot)]
    cfg = TracksConfig()
    with tempfile.TemporaryDirectory() as tmp:
        cache = Path(tmp) / "annotations"
        annindex.build(nusc).save(cache)
        t_cold = min(_time(lambda: ours(nusc, entries, cfg)) for _ in range(repeats))
        t_warm = min(_time(lambda: ours(nusc, entries, cfg, cache)) for _ in range(repeats))
    t_ref = min(_time(lambda: reference(helper, entries)) for _ in range(repeats))
    n = len(entries)
    emit(f"tracks+states  {n} entries | PredictHelper loop {n / t_ref:,.0f}/s | ours, index built "
          f"{n / t_cold:,.0f}/s = {t_ref / t_cold:.1f}x | ours, cached index (every split after the first) "
          f"{n / t_warm:,.0f}/s = {t_ref / t_warm:.1f}x (target >= 20x)")
    return {"entries": n, "ratio_cold": t_ref / t_cold, "ratio_warm": t_ref / t_warm}


def _time(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0
