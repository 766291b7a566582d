"""Write-then-rename helpers: a reader never sees a half-written file or directory.

Temporary names are made by `tempfile` (O_EXCL, a random suffix), never a predictable name that may
already be a symlink to somewhere else: what is written lands in a file or folder this process created.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from capsprep.pipeline.errors import located


def tmp_file(path: Path) -> Path:
    """A new, empty file beside `path`, created by this call (O_EXCL), to be renamed onto it."""
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.tmp-")
    os.close(fd)
    return Path(name)


def tmp_dir(path: Path, what: str = "tmp") -> Path:
    """A new, empty folder beside `path`, created by this call."""
    return Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.{what}-"))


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
    os.replace(tmp, path)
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

