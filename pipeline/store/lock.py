"""One writer per output: a stage holds an exclusive `fcntl.flock` on OUT/.locks/<stage>-<split>.lock.

A second run of the same stage on the same split and output refuses at once with a line naming
the process that holds the lock. The kernel drops a flock when its process dies (even by kill -9),
so a lock left by a killed run never blocks: the file may stay, the lock does not.

The lock file is written (the holder's pid), so it is opened with O_NOFOLLOW and must be a regular
file: a symlink planted in OUT/.locks would otherwise make a stage write wherever it points.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import stat
from collections.abc import Iterator
from pathlib import Path

from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.store import layout


def _open_lock(path: Path) -> int:
    if path.parent.is_symlink():
        raise CapsprepError(f"{path.parent} is a symbolic link, not a folder of ours: remove it")
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o666)
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise CapsprepError(f"lock {path} is a symbolic link: remove it (a stage writes through none)") from None
        raise
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise CapsprepError(f"lock {path} is not a regular file: remove it")
    return fd


@contextlib.contextmanager
def output_lock(out: Path, name: str) -> Iterator[None]:
    lock_dir = layout.locks(out)
    lock_dir.mkdir(parents=True, exist_ok=True)
    fd = _open_lock(lock_dir / f"{name}.lock")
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
