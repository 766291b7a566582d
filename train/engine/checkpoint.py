"""Checkpoints that say when they are damaged: every file carries the SHA-256 of its contents.

Written atomically and fsynced (a kill mid-write leaves the old file), but files still get damaged
afterwards: a copy cut short, a full disk elsewhere, a bad sector. A damaged checkpoint must never
load as weights, and must never end in a traceback from deep inside torch's zip reader.

The file is one header line, `capsprep-checkpoint 1 <sha256 of the rest>`, then the torch.save bytes
of the checkpoint itself: one serialisation and one hash (a ResNet-50 run's 300 MB with Adam's moments
hashes in under a second). Checkpoints from before this format (a bare torch.save) still load; there is
nothing to check them against.
"""

from __future__ import annotations

import hashlib
import io
from pathlib import Path

import torch

from pipeline.errors import CapsprepError
from pipeline.store.atomic import write_bytes
from train.config import config_from_dict
from train.models.registry import get_model

MAGIC = b"capsprep-checkpoint 1 "


class DamagedCheckpoint(CapsprepError):
    """The file is there but is not a whole checkpoint."""


def save(path: Path, obj: dict) -> None:
    """Serialise in memory, checksum, then one atomic, fsynced write."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    payload = buf.getbuffer()
    write_bytes(path, MAGIC + hashlib.sha256(payload).hexdigest().encode() + b"\n" + payload)


def load(path: Path, map_location=None) -> dict:
    """The checkpoint at `path`; DamagedCheckpoint (one line: the file and what is wrong) when it is not whole."""
    path = Path(path)
    data = path.read_bytes()
    if data.startswith(MAGIC):
        head = len(MAGIC) + 64
        want, payload = data[len(MAGIC):head], memoryview(data)[head + 1:]
        if data[head:head + 1] != b"\n" or hashlib.sha256(payload).hexdigest().encode() != want:
            raise DamagedCheckpoint(f"checkpoint {path} is damaged (its contents do not match their SHA-256)")
    else:  # written before checkpoints carried a checksum
        payload = memoryview(data)
    try:
        obj = torch.load(io.BytesIO(payload), weights_only=False, map_location=map_location)
    except Exception as e:  # torch's zip reader and the unpickler say it in many ways
        raise DamagedCheckpoint(f"checkpoint {path} is damaged (unreadable: {type(e).__name__})") from None
    if not isinstance(obj, dict):
        raise DamagedCheckpoint(f"checkpoint {path} is damaged (holds a {type(obj).__name__}, not a checkpoint)")
    return obj


def sound(path: Path) -> dict | None:
    """The checkpoint at `path` when it exists and is whole, else None."""
    try:
        return load(path) if Path(path).is_file() else None
    except DamagedCheckpoint:
        return None


def resume_from(last: Path, device) -> dict:
    """last.pt, or one line saying what to do when it is damaged (best.pt, when sound, is a way back)."""
    try:
        return load(last, map_location=device)
    except DamagedCheckpoint as e:
        best = sound(last.with_name("best.pt"))
        way = (f"{last.with_name('best.pt')} is sound (epoch {best['epoch']}): copy it over last.pt to resume from "
               f"there, or start afresh in a new --run-dir" if best is not None else
               "no sound best.pt beside it: start afresh in a new --run-dir")
        raise DamagedCheckpoint(f"{e}; {way}") from None


def load_model(path: Path):
    path = Path(path)
    if not path.is_file():
        raise CapsprepError(f"checkpoint {path} is missing: run `capstrain fit` first")
    try:
        ck = load(path)
    except DamagedCheckpoint as e:
        raise DamagedCheckpoint(f"{e}: restore it from a copy, or train the run again (`capstrain fit "
                                           f"--resume` continues from a sound last.pt)") from None
    cfg = config_from_dict(ck["config"])
    model = get_model(cfg.model)
    try:
        model.load_state_dict(ck["model"])
    except RuntimeError:
        msg = (f"{path} holds weights of another model than its config's {cfg.model.name!r} "
               f"(maps of {cfg.model.maps_of}): it was copied or edited; retrain with `capstrain fit`")
        raise CapsprepError(msg) from None
    return model, cfg
