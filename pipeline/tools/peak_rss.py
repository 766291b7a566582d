"""The peak memory of a process and everything it started: the sum of their RSS, sampled.

`getrusage` gives the largest single process, which misses forked workers that run side by side;
this sums the resident memory of the whole tree every `interval` seconds, the number a user sees
when the machine runs out. Pages shared after a fork count once per process: an upper bound.
"""

from __future__ import annotations

import threading

import psutil


def tree_rss(pid: int) -> int:
    """Resident bytes of `pid` and all its descendants now (0 when it is gone)."""
    try:
        root = psutil.Process(pid)
        procs = [root, *root.children(recursive=True)]
    except psutil.Error:
        return 0
    total = 0
    for p in procs:
        try:
            total += p.memory_info().rss
        except psutil.Error:  # a worker that ended between the listing and the read
            pass
    return total


class PeakRSS:
    """`with PeakRSS(pid) as m: ...` then `m.peak`: the largest tree_rss(pid) seen while inside."""

    def __init__(self, pid: int, interval: float = 0.05):
        self.pid, self.interval, self.peak = pid, interval, 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, daemon=True)

    def _watch(self) -> None:
        while True:
            self.peak = max(self.peak, tree_rss(self.pid))
            if self._stop.wait(self.interval):
                return

    def __enter__(self) -> PeakRSS:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, tree_rss(self.pid))
