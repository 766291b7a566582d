"""Checkpoints that say when they are damaged: every file carries the SHA-256 of its contents.

Written atomically and fsynced (a kill mid-write leaves the old file), but files still get damaged
afterwards: a copy cut short, a full disk elsewhere, a bad sector. A damaged checkpoint must never
load as weights, and must never end in a traceback from deep inside torch's zip reader.

The file is a torch.save of {"capsprep_checkpoint": 1, "sha256": …, "payload": bytes}, where the payload
is the torch.save of the checkpoint itself. Checkpoints from before this format (a plain dict) still
load; there is nothing to check them against.
"""

from __future__ import annotations

import hashlib
import io
from pathlib import Path

import torch

from pipeline.atomic import write_bytes
from pipeline.errors import CapsprepError

FORMAT = 1


class DamagedCheckpoint(CapsprepError):
    """The file is there but is not a whole checkpoint."""


def save(path: Path, obj: dict) -> None:
    """Serialise in memory, checksum, then one atomic, fsynced write."""
    inner = io.BytesIO()
    torch.save(obj, inner)
    payload = inner.getvalue()
    outer = io.BytesIO()
    torch.save({"capsprep_checkpoint": FORMAT, "sha256": hashlib.sha256(payload).hexdigest(), "payload": payload},
               outer)
    write_bytes(path, outer.getvalue())


def load(path: Path, map_location=None) -> dict:
    """The checkpoint at `path`; DamagedCheckpoint (one line: the file and what is wrong) when it is not whole."""
    path = Path(path)
    try:
        obj = torch.load(path, weights_only=False, map_location=map_location)
    except FileNotFoundError:
        raise
    except Exception as e:  # torch's zip reader and the unpickler say it in many ways
        why = "truncated" if "central directory" in str(e) or "failed finding" in str(e) else "unreadable"
        raise DamagedCheckpoint(f"checkpoint {path} is damaged ({why}: {type(e).__name__})") from None
    if not isinstance(obj, dict):
        raise DamagedCheckpoint(f"checkpoint {path} is damaged (holds a {type(obj).__name__}, not a checkpoint)")
    if "capsprep_checkpoint" not in obj:
        return obj  # written before checkpoints carried a checksum
    payload = obj.get("payload")
    if not isinstance(payload, bytes) or hashlib.sha256(payload).hexdigest() != obj.get("sha256"):
        raise DamagedCheckpoint(f"checkpoint {path} is damaged (its contents do not match their SHA-256)")
    return torch.load(io.BytesIO(payload), weights_only=False, map_location=map_location)


def sound(path: Path) -> dict | None:
    """The checkpoint at `path` when it exists and is whole, else None."""
    try:
        return load(path) if Path(path).is_file() else None
    except DamagedCheckpoint:
        return None
