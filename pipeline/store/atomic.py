"""Write-then-rename helpers: a reader never sees a half-written file or directory.

Temporary names are made by `tempfile` (O_EXCL, a random suffix), never a predictable name that may
already be a symlink to somewhere else: what is written lands in a file or folder this process created.
`tempfile` makes them private (0600 / 0700) whatever the umask. What is renamed into place gets the mode
`open()` / `mkdir()` would have given it (0666 / 0777 less the umask), so that a team's shared output folder is
as readable as its umask allows: a file as soon as it is made (`new_file`: nothing can be planted inside a
file), a folder only once it is filled, just before its rename (`rename_into_place`: while it is filled it is
ours alone, so nobody, not even a group member under umask 002, can plant a link inside it).
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import stat
import tempfile
from collections.abc import Iterator
from pathlib import Path

from capsprep.pipeline.errors import CapsprepError, located


def umask() -> int:
    """The process's umask, read without changing it where Linux says it (another thread may be creating a file
    meanwhile); elsewhere set and restored at once."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    old = os.umask(0o022)
    os.umask(old)
    return old


def new_file(folder: Path, prefix: str) -> tuple[int, Path]:
    """(an open descriptor, the name) of a new, empty file in `folder`, created by this call (O_EXCL), with the
    mode open() would give it: it is to be renamed onto a name that others read."""
    fd, name = tempfile.mkstemp(dir=folder, prefix=prefix)
    os.fchmod(fd, 0o666 & ~umask())
    return fd, Path(name)


def write_new(path: Path, data: bytes) -> None:
    """Write `data` to a file that this call creates at `path` (O_EXCL | O_NOFOLLOW: never through a link, never
    over another file), with the mode open() would give it: for a fixed name inside a private folder."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o666)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def private_dir(folder: Path, prefix: str) -> Path:
    """A new, empty folder in `folder`, created by this call, ours alone (0700) until `rename_into_place`."""
    return Path(tempfile.mkdtemp(dir=folder, prefix=prefix))


def rename_into_place(tmp: Path, path: Path) -> None:
    """Rename a filled private temporary folder onto `path`, first giving it the mode mkdir() would have."""
    os.chmod(tmp, 0o777 & ~umask())
    os.replace(tmp, path)


def tmp_file(path: Path) -> Path:
    """A new, empty file beside `path`, created by this call (O_EXCL), to be renamed onto it."""
    fd, name = new_file(path.parent, f".{path.name}.tmp-")
    os.close(fd)
    return name


def tmp_dir(path: Path, what: str = "tmp") -> Path:
    """A new, empty folder beside `path`, created by this call."""
    return private_dir(path.parent, f".{path.name}.{what}-")


@contextlib.contextmanager
def atomic_dir(path: Path, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary directory beside `path`; on success it replaces `path` in one rename.

    On failure the temporary directory is removed and any previous `path` is left untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_dir(path)
    try:
        yield tmp
    except OSError as e:
        shutil.rmtree(tmp, ignore_errors=True)
        raise located(e, path) from e
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None
    if path.exists():
        if not overwrite and any(path.iterdir()):
            shutil.rmtree(tmp, ignore_errors=True)
            raise FileExistsError(path)
        old = tmp_dir(path, "old")  # empty: a folder renames onto it
        os.replace(path, old)
    rename_into_place(tmp, path)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


@contextlib.contextmanager
def atomic_file(path: Path) -> Iterator[Path]:
    """Yield a temporary file name beside `path`; on success it is renamed onto `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_file(path)
    try:
        yield tmp
        os.replace(tmp, path)
    except OSError as e:
        raise located(e, path) from e
    finally:
        if tmp.exists() or tmp.is_symlink():
            tmp.unlink()


def write_bytes(path: Path, data: bytes) -> None:
    """Write `data` to `path` atomically and durably (fsync before the rename)."""
    with atomic_file(Path(path)) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())


def write_text(path: Path, text: str) -> None:
    write_bytes(path, text.encode())


def append_text(path: Path, text: str) -> None:
    """Append `text` to the regular file `path` (made when missing, with open()'s mode), through no link: a
    symbolic link planted at `path` is refused, never followed, and so is anything but a regular file."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o666)
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise CapsprepError(f"{path} is a symbolic link: remove it (capsprep writes through none)") from None
        raise located(e, path) from e
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise CapsprepError(f"{path} is not a regular file: remove it")
        os.write(fd, text.encode())
        os.fsync(fd)
    finally:
        os.close(fd)
