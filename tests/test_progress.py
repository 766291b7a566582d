"""Progress bars: tqdm's on a terminal; in a log file, whole lines with the rate and the time left."""

from __future__ import annotations

import io
import time

from capsprep.pipeline import progress


class _Log(io.StringIO):
    def isatty(self) -> bool:
        return False


def test_in_a_log_a_long_stage_writes_whole_lines_with_rate_and_time_left_never_a_carriage_return(monkeypatch):
    monkeypatch.setattr(progress, "LOG_EVERY_S", 0.05)
    log = _Log()
    with progress.bar(20, "render train", "sample", file=log) as bar:
        for _ in range(20):
            time.sleep(0.01)
            bar.update()
    text = log.getvalue()
    assert "\r" not in text and "\x1b" not in text
    lines = text.splitlines()
    assert 2 <= len(lines) <= 10  # a line per interval, not one per update
    assert all(line.startswith("render train: ") and " left, " in line and "sample/s" in line for line in lines)
    assert lines[-1].startswith("render train: 100% 20/20 samples")
    assert text.endswith("\n")


def test_in_a_log_work_shorter_than_the_interval_says_nothing():
    log = _Log()
    with progress.bar(1000, "states train", "entry", file=log) as bar:
        bar.update(1000)
    assert log.getvalue() == ""


def test_a_disabled_bar_writes_nothing_anywhere():
    log = _Log()
    with progress.bar(10, "x", "sample", enabled=False, file=log) as bar:
        bar.update(10)
    assert log.getvalue() == ""
