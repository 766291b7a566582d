"""Paths built from what we read: a name taken from data or from the environment (a bucket's key, a staging marker's
prefix, a rank) is joined under its root by `join_under`, the one function that does it, and a number taken from
the environment is read by `env_int`. Both refuse in one line what would leave the root or is not of its kind.
"""

from __future__ import annotations

import os
from pathlib import Path, PurePosixPath

from capsprep.pipeline.errors import CapsprepError


def plain_name(name: str, what: str, root) -> tuple[str, ...]:
    """The parts of a relative `name` of plain parts ('/'-separated), or one line naming `what` it is: an absolute
    name, a '..' or '.' part, an empty one, a backslash or a NUL would place it elsewhere than under `root`."""
    text = str(name)
    parts = PurePosixPath(text).parts
    if (not text or "\0" in text or "\\" in text or text.startswith("/") or not parts
            or any(p in ("", ".", "..") for p in text.split("/"))):
        raise CapsprepError(f"{what} {text!r} is not a plain relative name: refused (it would be written outside "
                            f"{root})")
    return parts


def join_under(root: Path, name: str, what: str) -> Path:
    """`root / name` for a plain relative `name` (`plain_name`), or one line naming `what` it is."""
    path = Path(root).joinpath(*plain_name(name, what, root))
    if os.path.commonpath([os.path.abspath(root), os.path.abspath(path)]) != os.path.abspath(root):
        raise CapsprepError(f"{what} {str(name)!r} leads outside {root}: refused")
    return path


def env_int(name: str, default: int, lo: int = 0, hi: int = 1 << 20) -> int:
    """The integer in environment variable `name` (`default` when unset), within [lo, hi], or one line."""
    raw = os.environ.get(name)
    if raw is None:
        return default
    try:
        value = int(raw.strip())
    except ValueError:
        raise CapsprepError(f"environment variable {name}={raw!r} is not an integer") from None
    if not lo <= value <= hi:
        raise CapsprepError(f"environment variable {name}={value} is outside {lo}..{hi}")
    return value
