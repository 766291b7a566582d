"""Checkpoints that say when they are damaged: every file carries the SHA-256 of its contents.

Written atomically and fsynced (a kill mid-write leaves the old file), but files still get damaged
afterwards: a copy cut short, a full disk elsewhere, a bad sector. A damaged checkpoint must never
load as weights, and must never end in a traceback from deep inside torch's zip reader.

The file is one header line, `capsprep-checkpoint 1 <sha256 of the rest>`, then the torch.save bytes
of the checkpoint itself: one serialisation and one hash (a ResNet-50 run's 300 MB with Adam's moments
hashes in under a second). Checkpoints from before this format (a bare torch.save) still load; there is
nothing to check them against.

The hash says a file is whole, not that it is safe: anyone can write a valid header. So a checkpoint is
loaded with `weights_only=True`, torch's unpickler that builds tensors and plain data (dicts, lists, numbers,
strings) and calls no code named in the file; the config is a JSON string inside it, and the generators'
states are tensors and numbers. A checkpoint that needs anything more (an old one with numpy's RNG state, or
a crafted one) is refused in one line.
"""

from __future__ import annotations

import hashlib
import io
import json
import pickle
import re
from pathlib import Path

import torch

from capsprep.pipeline.config import StatesConfig
from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.splits import HOLDOUT
from capsprep.pipeline.store.atomic import write_bytes
from capsprep.pipeline.store.readers import current_version_id
from capsprep.train.config import config_from_dict
from capsprep.train.models.registry import get_model

MAGIC = b"capsprep-checkpoint 1 "


class DamagedCheckpoint(CapsprepError):
    """The file is there but is not a whole checkpoint."""


class UnsafeCheckpoint(CapsprepError):
    """The file is whole but holds more than weights and plain data: it is never loaded."""


def save(path: Path, obj: dict) -> None:
    """Serialise in memory (the config as JSON), checksum, then one atomic, fsynced write."""
    buf = io.BytesIO()
    torch.save({**obj, "config": json.dumps(obj["config"])} if isinstance(obj.get("config"), dict) else obj, buf)
    payload = buf.getbuffer()
    write_bytes(path, MAGIC + hashlib.sha256(payload).hexdigest().encode() + b"\n" + payload)


def load(path: Path) -> dict:
    """The checkpoint at `path`; DamagedCheckpoint (one line: the file and what is wrong) when it is not whole.

    Its tensors land on the CPU whatever device wrote them (a GPU's run loads on a machine without one, and the
    generators' states must be CPU tensors): `load_state_dict` then copies them onto the model's and the
    optimiser's device."""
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
        obj = torch.load(io.BytesIO(payload), weights_only=True, map_location="cpu")
    except pickle.UnpicklingError as e:  # the weights-only unpickler met a global it does not build
        m = re.search(r"GLOBAL (\S+)", str(e))
        what = f" (it names {m.group(1)})" if m else ""
        raise UnsafeCheckpoint(f"checkpoint {path} holds more than weights and plain data{what}: refused, it is "
                               f"never unpickled (an old or a foreign checkpoint: retrain it)") from None
    except Exception as e:  # torch's zip reader and the unpickler say it in many ways
        raise DamagedCheckpoint(f"checkpoint {path} is damaged (unreadable: {type(e).__name__})") from None
    if not isinstance(obj, dict):
        raise DamagedCheckpoint(f"checkpoint {path} is damaged (holds a {type(obj).__name__}, not a checkpoint)")
    if isinstance(obj.get("config"), str):
        try:
            obj["config"] = json.loads(obj["config"])
        except json.JSONDecodeError:
            raise DamagedCheckpoint(f"checkpoint {path} is damaged (its config is not JSON)") from None
    problem = fields_problem(obj)
    if problem:
        raise UnusableCheckpoint(f"checkpoint {path} {problem}: refused (retrain it)")
    return obj


class UnusableCheckpoint(CapsprepError):
    """The file is whole and safe but what it holds cannot be used: a field missing or of the wrong kind,
    weights or statistics that are not finite."""


def fields_problem(ck: dict) -> str | None:
    """What makes a loaded checkpoint unusable, checked before any of it is used (its schema: `model` a dict of
    finite tensors, `config` a dict, `epoch` an integer >= 0, a recorded standardisation that can standardise),
    or None."""
    model, epoch = ck.get("model"), ck.get("epoch", 0)
    if not isinstance(model, dict) or not model or not all(isinstance(t, torch.Tensor) for t in model.values()):
        return "holds no weights (its 'model' is not a dict of tensors)"
    if not isinstance(ck.get("config"), dict):
        return "holds no config"
    if not isinstance(epoch, int) or isinstance(epoch, bool) or epoch < 0:
        return f"has no usable epoch ({epoch!r})"
    bad = [k for k, t in model.items() if t.is_floating_point() and not bool(torch.isfinite(t).all())]
    if bad:  # a run that diverged: its weights would predict NaN everywhere
        return f"holds non-finite weights ({', '.join(bad[:3])}{', ...' if len(bad) > 3 else ''})"
    std = ck.get("standardisation")
    if std is not None:
        try:
            # as many as it recorded: a model on the devkit's raster feeds its 4-value state vector raw (mean 0, std 1)
            StatesConfig().checked(std.get("mean"), std.get("std"), "it", n=len(std.get("mean") or ()))
        except (CapsprepError, AttributeError, TypeError) as e:
            return f"records statistics it cannot standardise with ({str(e).removeprefix('it: ')})"
    return None


def sound(path: Path) -> dict | None:
    """The checkpoint at `path` when it exists and is whole, else None."""
    try:
        return load(path) if Path(path).is_file() else None
    except DamagedCheckpoint:
        return None


def resume_from(last: Path) -> dict:
    """last.pt, or one line saying what to do when it is damaged (best.pt, when sound, is a way back)."""
    try:
        return load(last)
    except DamagedCheckpoint as e:
        best = sound(last.with_name("best.pt"))
        way = (f"{last.with_name('best.pt')} is sound (epoch {best['epoch']}): copy it over last.pt to resume from "
               f"there, or start afresh in a new --run-dir" if best is not None else
               "no sound best.pt beside it: start afresh in a new --run-dir")
        raise DamagedCheckpoint(f"{e}; {way}") from None


def check_trained_stores(trained: dict, today: dict, path: Path, allow: bool) -> None:
    """Refuse a checkpoint whose run read other stores than today's (rendered again since), unless allowed:
    its weights, statistics and selection describe the stores it read. `today`: role -> the version now
    (`readers.current_version_id`: a folder's store_id, a bucket's snapshot; None: gone)."""
    changed = [f"{role} ({trained[role]} -> {today[role]})" for role in ("train", "val")
               if role in trained and today.get(role) is not None and today[role] != trained[role]]
    changed += [f"--also-train store {k + 1} ({a} -> {b})"  # the same specs (the configs match): rendered again
                for k, (a, b) in enumerate(zip(trained.get("also_train", ()), today.get("also_train", ()))) if a != b]
    if changed and not allow:
        raise CapsprepError(f"{path} was trained on other stores than today's: {', '.join(changed)} were rendered "
                            f"again since; retrain, or pass --allow-changed-stores to use it on them anyway")


def read(path: Path) -> dict:
    """The checkpoint at `path`, or one line saying what to do when it is missing or damaged."""
    path = Path(path)
    if not path.is_file():
        raise CapsprepError(f"checkpoint {path} is missing: run `capstrain fit` first")
    try:
        return load(path)
    except DamagedCheckpoint as e:
        raise DamagedCheckpoint(f"{e}: restore it from a copy, or train the run again (`capstrain fit "
                                           f"--resume` continues from a sound last.pt)") from None


def model_of(ck: dict, path: Path):
    """(model, config) of a read checkpoint: its config's model with its weights."""
    cfg = config_from_dict(ck["config"])
    model = get_model(cfg.model)
    try:
        model.load_state_dict(ck["model"])
    except RuntimeError:
        msg = (f"{path} holds weights of another model than its config's {cfg.model.name!r} "
               f"(maps of {cfg.model.maps_of}): it was copied or edited; retrain with `capstrain fit`")
        raise CapsprepError(msg) from None
    return model, cfg


def load_model(path: Path, out=None, allow_changed_stores: bool = False, check=None):
    """(model, config) of a trained predictor's checkpoint; with `out`, refused when the stores its run read were
    rendered again. `check(model, config)` runs before that: what no flag can allow (a store of other layers) is
    said first. A pretrain-map run's checkpoint (a map encoder, the rest at its init) is refused in one line."""
    ck = read(path)
    if ck.get("pretrain_map"):
        raise CapsprepError(f"{path} is a pretrain-map run's (its map encoder pretrained, the predictor at its init): "
                            f"it predicts nothing yet; train one from it with `capstrain fit --init-from "
                            f"{Path(path).parent} --init-parts encoder`")
    model, cfg = model_of(ck, path)
    if check is not None:
        check(model, cfg)
    if out is not None:
        roles = {"train": cfg.train_split, "val": cfg.train_split if cfg.val_split == HOLDOUT else cfg.val_split}
        today = {role: current_version_id(out, split) for role, split in roles.items() if split}
        check_trained_stores(ck.get("store_ids", {}), today, path, allow_changed_stores)
    return model, cfg
