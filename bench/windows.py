"""A loader's samples/s over a span long enough to mean something, the same rule for every side of a comparison.

Thirty batches after the first were the old window: half a second of our loader at 0 workers, a few shard reads
on 2 cores, so one run said little (its ratio to trajdata swung 23-42x between days with the code unchanged).
Now each setting is read for at least `seconds` and at least `min_windows` windows of `batches` batches, and the
rate is the samples over the whole span (the throughput a training loop sees, periodic costs included). The
windows' own rates are kept, so a record shows how steady the span was.

It imports nothing but the standard library: `bench/peers_trajdata.py` runs it in trajdata's venv.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Iterator


def rate(batch_sizes: Iterator[int], batches: int = 30, seconds: float = 20.0, min_windows: int = 3,
         clock: Callable[[], float] = time.perf_counter) -> dict:
    """Samples/s over windows of `batches` batches drawn from `batch_sizes` (each item: one batch's size).

    Reads until `seconds` have passed and `min_windows` windows are done, or the iterator ends (an epoch's end: the
    last, partial window counts in the span but not among the windows). Returns {"samples_per_s", "samples",
    "seconds", "windows": [samples/s of each full window], "median", "spread": (max - min) / median}.
    """
    if batches < 1 or seconds < 0 or min_windows < 1:
        raise ValueError(f"batches >= 1, seconds >= 0 and min_windows >= 1, got {batches}, {seconds}, {min_windows}")
    windows: list[float] = []
    start = clock()
    samples, ended = 0, False
    while not ended and (len(windows) < min_windows or clock() - start < seconds):
        t, n, k = clock(), 0, 0
        for k, size in enumerate(batch_sizes, 1):
            n += size
            if k == batches:
                break
        else:
            ended = True
        samples += n
        if k == batches:
            windows.append(n / (clock() - t))
    span = clock() - start
    median = statistics.median(windows) if windows else samples / span
    return {"samples_per_s": samples / span, "samples": samples, "seconds": span, "windows": windows,
            "median": median, "spread": (max(windows) - min(windows)) / median if len(windows) > 1 else 0.0}
