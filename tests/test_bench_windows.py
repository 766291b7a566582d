"""`bench.windows.rate`: a loader's samples/s over a long enough span, the same rule for us and for trajdata."""

from __future__ import annotations

import itertools

import pytest

from bench.windows import rate


class Clock:
    """A clock that each batch drawn moves on by its cost (s), so the rates are exact."""

    def __init__(self):
        self.now = 0.0

    def __call__(self) -> float:
        return self.now

    def batches(self, costs, size=32):
        for c in costs:
            self.now += c
            yield size


def test_reads_until_the_time_is_spent_and_counts_the_whole_span():
    clock = Clock()
    r = rate(clock.batches(itertools.repeat(0.125)), batches=10, seconds=5.0, clock=clock)  # binary-exact costs
    assert r["seconds"] == 5.0
    assert len(r["windows"]) == 4 and r["samples"] == 40 * 32
    assert r["samples_per_s"] == pytest.approx(256.0) and r["median"] == pytest.approx(256.0)
    assert r["spread"] == pytest.approx(0.0)


def test_reads_at_least_the_windows_asked_for_however_slow():
    clock = Clock()
    r = rate(clock.batches(itertools.repeat(1.0)), batches=2, seconds=0.5, min_windows=3, clock=clock)
    assert len(r["windows"]) == 3 and r["seconds"] == pytest.approx(6.0)


def test_a_slow_stretch_is_in_the_throughput_and_in_the_spread_not_in_the_median():
    clock = Clock()
    costs = [0.1] * 10 + [1.0] * 10 + [0.1] * 20  # one window of ten batches ten times slower
    r = rate(clock.batches(costs), batches=10, seconds=0.0, min_windows=4, clock=clock)
    assert r["windows"] == pytest.approx([320.0, 32.0, 320.0, 320.0])
    assert r["median"] == pytest.approx(320.0)
    assert r["samples_per_s"] == pytest.approx(40 * 32 / 13.0)
    assert r["spread"] == pytest.approx((320 - 32) / 320)


def test_an_epochs_end_stops_the_span_and_its_partial_window_counts_only_in_the_samples():
    clock = Clock()
    r = rate(clock.batches([0.1] * 25), batches=10, seconds=100.0, clock=clock)
    assert len(r["windows"]) == 2 and r["samples"] == 25 * 32
    assert r["samples_per_s"] == pytest.approx(320.0)


def test_an_epoch_shorter_than_one_window_still_gives_its_rate():
    clock = Clock()
    r = rate(clock.batches([0.5] * 3), batches=10, seconds=1.0, clock=clock)
    assert r["windows"] == [] and r["median"] == pytest.approx(64.0) and r["spread"] == 0.0


@pytest.mark.parametrize("kw", [{"batches": 0}, {"seconds": -1.0}, {"min_windows": 0}])
def test_a_meaningless_span_is_refused(kw):
    with pytest.raises(ValueError):
        rate(iter([32]), **kw)
