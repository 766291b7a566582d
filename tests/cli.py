"""The CLIs run in-process: the same exit status and one-line errors as from a shell, without a new
interpreter's start-up (importing torch and the devkit: seconds a call). Subprocesses stay where the
process itself is under test: signals, rlimits, locks held by another process, kill -9."""

from __future__ import annotations

import contextlib
import io
import signal
from dataclasses import dataclass


@dataclass
class Result:
    returncode: int
    stdout: str
    stderr: str


def run(main, *args: str) -> Result:
    """`main(args)` (capsprep.pipeline.cli.main or capsprep.train.cli.main) as the shell runs it: its exit status
    and output."""
    out, err = io.StringIO(), io.StringIO()
    handler = signal.getsignal(signal.SIGTERM)  # run_cli installs its own: this process keeps pytest's
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                main([str(a) for a in args])
                rc = 0
            except SystemExit as e:
                rc = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    finally:
        signal.signal(signal.SIGTERM, handler)
    return Result(rc, out.getvalue(), err.getvalue())


def capsprep(*args) -> Result:
    from capsprep.pipeline.cli import main

    return run(main, *args)


def capstrain(*args) -> Result:
    from capsprep.train.cli import main

    return run(main, *args)
