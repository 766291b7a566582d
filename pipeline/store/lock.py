"""One writer per output: a stage holds an exclusive `fcntl.flock` on OUT/.locks/<stage>-<split>.lock.

A second run of the same stage on the same split and output refuses at once with a line naming
the process that holds the lock. The kernel drops a flock when its process dies (even by kill -9),
so a lock left by a killed run never blocks: the file may stay, the lock does not.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from collections.abc import Iterator
from pathlib import Path

from pipeline.errors import CapsprepError


@contextlib.contextmanager
def output_lock(out: Path, name: str) -> Iterator[None]:
    lock_dir = Path(out) / ".locks"
    lock_dir.mkdir(parents=True, exist_ok=True)
    path = lock_dir / f"{name}.lock"
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "?"
            raise CapsprepError(f"{name.replace('-', ' --split ', 1)} is already running on {out} (pid {holder}); "
                                f"wait for it to finish or stop it") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)  # closing the descriptor releases the lock
