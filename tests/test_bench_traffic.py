"""`bench.traffic`: how hard a split's futures are, by the shape of each agent's track (issue 45's measure)."""

from __future__ import annotations

import numpy as np
import pytest

from bench.traffic import of_split, shares

T, F = 5, 12  # observed steps (current last), future steps, at 2 Hz
PAST_T = np.arange(-T + 1, 1) * 500_000
FUTURE_T = np.arange(1, F + 1) * 500_000


def _track(path) -> tuple[np.ndarray, np.ndarray]:
    """Positions at the past and future steps of a car along `path(t)` (t in s), heading east now."""
    return (np.array([path(t / 1e6) for t in PAST_T]), np.array([path(t / 1e6) for t in FUTURE_T]))


def _of(*paths) -> object:
    past, future = zip(*(_track(p) for p in paths))
    n = len(paths)
    return shares(np.stack(past), np.tile(PAST_T, (n, 1)), np.zeros((n, T)), np.stack(future),
                  np.tile(FUTURE_T, (n, 1)))


def straight(t):
    return (10.0 * t, 0.0)


def turn_left(t):  # east at 10 m/s, then a quarter circle of 20 m radius, then north
    arc = 20 * np.pi / 2
    s = 10.0 * t
    if s <= 10:
        return (s, 0.0)
    if s <= 10 + arc:
        a = (s - 10) / 20
        return (10 + 20 * np.sin(a), 20 * (1 - np.cos(a)))
    return (30.0, 20 + s - 10 - arc)


def stops(t):  # brakes to a halt within 4 s
    return (10.0 * min(t, 4) - 1.25 * min(t, 4) ** 2 if t > 0 else 10.0 * t, 0.0)


def lane_change(t):  # 3.5 m to the left over seconds 1-4, straight again after
    return (10.0 * t, 3.5 * float(np.clip((t - 1) / 3, 0, 1)))


def slows(t):  # 10 m/s now, 4 m/s from second 3 on
    return (10.0 * t if t < 0 else 10 * min(t, 3) - 1.0 * min(t, 3) ** 2 + 4.0 * max(t - 3, 0), 0.0)


def test_a_straight_car_at_constant_speed_is_none_of_them():
    s = _of(straight)
    assert (s.entries, s.moving, s.turning, s.speed_change, s.lateral_shift) == (1, 1, 0.0, 0.0, 0.0)


@pytest.mark.parametrize("path, turning, speed_change, lateral", [
    (turn_left, 1.0, 0.0, 0.0), (lane_change, 0.0, 0.0, 1.0), (slows, 0.0, 1.0, 0.0)])
def test_each_kind_of_hard_future_is_told_by_its_shape(path, turning, speed_change, lateral):
    s = _of(path)
    assert (s.turning, s.speed_change, s.lateral_shift) == (turning, speed_change, lateral)


def test_an_agent_that_stops_counts_in_the_entries_but_in_no_share():
    s = _of(stops, turn_left)
    assert (s.entries, s.moving, s.turning) == (2, 1, 0.5)


def test_a_split_is_read_from_its_tracks_table(tiny_out):
    import pyarrow.parquet as pq

    s = of_split(tiny_out, "val")
    assert s.entries == pq.read_metadata(tiny_out / "tracks" / "val.parquet").num_rows
    assert 0 < s.moving <= s.entries and 0 <= s.turning <= 1
    assert of_split(tiny_out, "no_such_split") is None


@pytest.mark.slow  # 11 s: the 60-scene default (full_root), its tracks well under a second
def test_every_split_of_the_embedded_default_turns_more_than_a_fifth_of_the_time(full_root, tmp_path):
    # issue 45's bar, by its measure: the real recordings turn 29-34 %; the straights' val only 12 %
    from capsprep.pipeline.config import TracksConfig
    from capsprep.pipeline.stages.tracks import run_tracks

    for split in ("train", "train_val", "val"):
        run_tracks(full_root, "v1.0-trainval", tmp_path, split, TracksConfig())
        assert of_split(tmp_path, split).turning > 0.2, split
