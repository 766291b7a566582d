"""Benchmark: tracks + states (vectorised, ours) against a PredictHelper-per-entry reference loop.

Both start from the same loaded NuScenes tables and produce past/future positions and kinematics
for every challenge entry; printed as entries/s and their ratio (target >= 20x).
"""

from __future__ import annotations

import time

import numpy as np

from pipeline import nusc as door
from pipeline.config import SPLITS, TracksConfig
from pipeline.states import state_rows, targets
from pipeline.tracks import windows


def ours(nusc, entries: list[str], cfg: TracksConfig) -> np.ndarray:
    pairs = [tuple(e.split("_", 1)) for e in entries]
    idx = door.annotation_index(nusc, {i for i, _ in pairs})
    rows = np.fromiter((idx.key.get(p, -1) for p in pairs), np.int64, len(pairs))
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


def run(dataroot, version: str = "v1.0-mini", repeats: int = 3) -> dict:
    from nuscenes.prediction import PredictHelper

    nusc = door.open_nuscenes(dataroot, version)
    helper = PredictHelper(nusc)
    entries = [e for split in SPLITS for e in door.challenge_entries(split, dataroot)]
    cfg = TracksConfig()
    t_ours = min(_time(lambda: ours(nusc, entries, cfg)) for _ in range(repeats))
    t_ref = min(_time(lambda: reference(helper, entries)) for _ in range(repeats))
    res = {"entries": len(entries), "ours_per_s": len(entries) / t_ours, "ref_per_s": len(entries) / t_ref,
           "ratio": t_ref / t_ours}
    print(f"tracks+states  {len(entries)} entries | ours {res['ours_per_s']:,.0f}/s | "
          f"PredictHelper loop {res['ref_per_s']:,.0f}/s | ratio {res['ratio']:.1f}x (target >= 20x)")
    return res


def _time(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0
