"""Progress bars that read well on a terminal and in a log file.

On a terminal: tqdm as it is. Anywhere else (a log, CI, a scheduler's output file) tqdm's bar is one
line rewritten with carriage returns, thousands of them in a long stage, so it is shown instead as
whole lines, one every `LOG_EVERY_S` seconds and one at the end (none for work shorter than that),
each with the count, the rate and the time left.
"""

from __future__ import annotations

import os
import sys

from tqdm import tqdm

LOG_EVERY_S = 30.0  # a line in a log every this many seconds: a 30-min stage writes 60
LOG_FORMAT = "{desc}: {percentage:3.0f}% {n_fmt}/{total_fmt} {unit}s [{elapsed} elapsed, {remaining} left, {rate_fmt}]"
LOG_FORMAT_OPEN = "{desc}: {n_fmt} {unit}s [{elapsed} elapsed, {rate_fmt}]"  # no total known


class _LogLines(tqdm):
    """tqdm that writes each refresh as a line of its own, never a carriage return."""

    def display(self, msg: str | None = None, pos: int | None = None) -> bool:
        text = self.__str__() if msg is None else msg
        if not text or (msg is None and self.n == getattr(self, "_last_n", None)):
            return True  # close() after a line at the same count: once is enough
        self._last_n = self.n
        # close() adds the last newline itself, so each line starts the one before's end
        self.fp.write(("\n" if getattr(self, "_lines", 0) else "") + text.strip())
        self.fp.flush()
        self._lines = getattr(self, "_lines", 0) + 1
        return True


def to_terminal(stream=None) -> bool:
    stream = sys.stderr if stream is None else stream
    return hasattr(stream, "isatty") and stream.isatty() and os.environ.get("TERM") != "dumb"


def bar(total: int | None, desc: str, unit: str, enabled: bool = True, **kw) -> tqdm:
    """A progress bar of `total` `unit`s: tqdm's on a terminal, a line every LOG_EVERY_S s in a log."""
    if not enabled:
        return tqdm(total=total, disable=True)
    if to_terminal(kw.get("file")):
        return tqdm(total=total, desc=desc, unit=unit, **kw)
    kw["leave"] = True  # a log's lines are never taken back
    # the first line after LOG_EVERY_S too: work shorter than that says nothing but its stage's summary line
    return _LogLines(total=total, desc=desc, unit=unit, mininterval=LOG_EVERY_S, maxinterval=LOG_EVERY_S,
                     delay=LOG_EVERY_S,
                     miniters=1, bar_format=LOG_FORMAT if total else LOG_FORMAT_OPEN, ascii=True, **kw)
