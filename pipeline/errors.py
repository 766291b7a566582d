"""What a user sees when something goes wrong: one line on stderr and a non-zero exit, never a traceback.

Three kinds, one rule each:
- `CapsprepError`: bad input, a missing upstream stage, a wrong version (exit 2);
- an `OSError` anywhere in the exception chain (disk full, read-only, a file where a folder should
  be): the path and the cause in words (exit 1). Libraries often wrap the OS error in their own
  (pyarrow's "seek of closed file" while closing after ENOSPC), so the chain is searched;
- Ctrl-C or SIGTERM: "interrupted: rerun to continue" (exit 130 / 143). Every stage writes through
  the atomic helpers, so what was complete stays and the rerun picks up the rest.
"""

from __future__ import annotations

import errno
import os
import re
import signal

CAUSES = {
    errno.ENOSPC: "disk full",
    errno.EDQUOT: "disk quota exceeded",
    errno.EFBIG: "file too large for this file system or the size limit",
    errno.EACCES: "permission denied",
    errno.EPERM: "operation not permitted",
    errno.EROFS: "read-only file system",
    errno.ENOTDIR: "a file is in the way where a folder is needed",
    errno.EISDIR: "a folder is in the way where a file is needed",
    errno.EEXIST: "a file is in the way where a folder is needed",
    errno.EXDEV: "cannot rename across file systems",
    errno.ENOENT: "no such file or folder",
    errno.EIO: "input/output error (damaged disk or lost network mount)",
    errno.EMFILE: "too many open files",
}


class CapsprepError(Exception):
    """A user-facing problem: bad input, missing upstream stage, wrong version. Never a bug."""


class Interrupted(KeyboardInterrupt):
    """SIGTERM, raised where the process was so that `finally` blocks and atomic helpers clean up."""

    status = 128 + signal.SIGTERM


def located(e: OSError, path) -> OSError:
    """`e` with an errno and a path: libraries (pyarrow) raise OSErrors that carry neither as fields,
    only '[errno 28] No space left on device' in their message."""
    if e.errno is not None and e.filename is not None:
        return e
    code = e.errno
    if code is None:
        m = re.search(r"\[errno (\d+)\]", str(e), re.IGNORECASE)
        code = int(m.group(1)) if m else errno.EIO
    return OSError(code, os.strerror(code), str(e.filename if e.filename is not None else path))


def _in_chain(exc: BaseException | None, match) -> BaseException | None:
    """The first exception in exc's chain of causes / contexts (exc itself included) that `match` accepts."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if match(exc):
            return exc
        exc = exc.__cause__ or exc.__context__
    return None


def os_error_in(exc: BaseException | None) -> OSError | None:
    """The first OSError with an errno in exc's chain of causes / contexts (exc itself included)."""
    return _in_chain(exc, lambda x: isinstance(x, OSError) and x.errno is not None)


def interrupt_in(exc: BaseException | None) -> KeyboardInterrupt | None:
    """The Ctrl-C or SIGTERM that `exc` was raised while unwinding from, if any (exc itself included): a signal
    lands anywhere, and the cleanup it runs can fail in its turn (a descriptor the cut-off code had closed:
    EBADF). The user asked to stop; that is what to say."""
    return _in_chain(exc, lambda x: isinstance(x, KeyboardInterrupt))


def describe_os_error(e: OSError) -> str:
    """'disk full (ENOSPC) at /out/tracks/.train.parquet.tmp-12': the cause in words and the path."""
    cause = CAUSES.get(e.errno, e.strerror or "system error")
    code = errno.errorcode.get(e.errno, str(e.errno))
    path = e.filename if e.filename is not None else "?"
    where = f" at {path}" + (f" -> {e.filename2}" if e.filename2 else "")
    return f"{cause} ({code}){where}"


def _terminate(signum, frame) -> None:
    raise Interrupted()


def run_cli(group, prog: str, args: list[str] | None = None) -> None:
    """Run a click group so that user mistakes become one line on stderr and a non-zero exit.
    `args`: the command line (default: sys.argv[1:]), so that tests can run it in-process."""
    import sys

    import click

    if signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:
        signal.signal(signal.SIGTERM, _terminate)
    try:
        rc = group.main(args=args, standalone_mode=False, prog_name=prog)
        sys.exit(rc if isinstance(rc, int) else 0)
    except click.exceptions.Exit as e:
        sys.exit(e.exit_code)
    except click.ClickException as e:
        message = e.format_message()
        if isinstance(e, click.BadOptionUsage) and e.option_name == "--version":  # a stage's, not the tool's
            message += (f" (a command's --version names the nuScenes version folder, e.g. v1.0-trainval; the "
                        f"tool's own version is `{prog} --version`)")
        click.echo(f"{prog}: error: {message}", err=True)
        sys.exit(e.exit_code)
    except (click.exceptions.Abort, KeyboardInterrupt) as e:
        _interrupted(prog, e)
    except CapsprepError as e:
        if interrupt_in(e) is not None:  # raised by the cleanup of an interrupt: the interrupt is the news
            _interrupted(prog, e)
        click.echo(f"{prog}: error: {e}", err=True)
        sys.exit(2)
    except Exception as e:
        if interrupt_in(e) is not None:
            _interrupted(prog, e)
        ose = os_error_in(e)
        if ose is None:
            raise
        click.echo(f"{prog}: error: {describe_os_error(ose)}; earlier outputs are unchanged", err=True)
        sys.exit(1)


def _interrupted(prog: str, e: BaseException) -> None:
    """'interrupted: rerun to continue', and the signal's exit status (130 Ctrl-C, 143 SIGTERM)."""
    import atexit
    import logging
    import sys
    import warnings

    import click

    # zarr's reads run on an asyncio loop in a background thread: tasks and coroutines cut off by the signal are
    # reported at shutdown ("Task was destroyed but it is pending!", "coroutine ... was never awaited"). They
    # hold nothing.
    logging.getLogger("asyncio").disabled = True
    warnings.filterwarnings("ignore", message="coroutine .* was never awaited", category=RuntimeWarning)
    warnings.filterwarnings("ignore", message="Enable tracemalloc", category=RuntimeWarning)
    # zarr's exit hook stops that loop, waits 0.2 s for its thread, then closes it: a read that the signal cut
    # off can keep the loop running past the wait, and closing a running loop raises a traceback at exit (CI
    # saw it after a SIGTERM mid-epoch). The loop's thread is a daemon, and an interrupted run keeps nothing of
    # what it was reading: let the interpreter's exit end it.
    zarr_sync = sys.modules.get("zarr.core.sync")
    if zarr_sync is not None:
        atexit.unregister(zarr_sync.cleanup_resources)
    click.echo(f"{prog}: interrupted: rerun to continue", err=True)
    signalled = interrupt_in(e)  # e itself, or behind click's Abort or the error its cleanup raised
    sys.exit(getattr(signalled, "status", 128 + signal.SIGINT))


def spelled(command) -> str:
    """A command that a message suggests, as text: `command` itself, or what a function given instead builds
    (`store.advice.later`: the options in force are looked up only when a message needs them)."""
    return command() if callable(command) else command
