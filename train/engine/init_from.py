"""`fit --init-from`: start a run from another run's weights (the whole model, or its map encoder only).

A checkpoint is loaded weights-only (`checkpoint.load`), checked against the run being started before any of
it is copied (the model, its layers, every copied tensor's shape), and recorded in the new run's checkpoints,
so that a fine-tuned model says where it came from (`capstrain summary`).

The states' standardisation is refitted on the new training split by default: its buffers (the statistics
and what the agent frame derives from them) are the new split's, and the copied weights read states
standardised the new way. `keep_standardisation` keeps the source's instead: the new split's states are then
standardised with the source's statistics, in training and in evaluation (the run's splits.json carries them).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from capsprep.pipeline.config import StatesConfig
from capsprep.pipeline.errors import CapsprepError
from capsprep.train.config import ModelConfig, config_from_dict
from capsprep.train.engine import checkpoint

PARTS = ("all", "encoder")
# Buffers that hold the states' standardisation (predictors.py): refitted on the new split unless kept.
STANDARDISATION = ("state_mean", "state_std", "frame_mean", "frame_std", "chunk_centre")


@dataclass(frozen=True)
class Source:
    """A checkpoint to start from: its weights, config and standardisation, and how it is named."""

    path: Path
    state: dict  # the model's state_dict
    model: ModelConfig
    mean: np.ndarray | None  # the statistics its states were standardised with (None: not recorded)
    std: np.ndarray | None
    record: dict  # what the new run's checkpoints say of it


def checkpoint_path(given: str | Path) -> Path:
    """A run dir's best.pt, or the checkpoint file itself."""
    path = Path(given)
    if path.is_dir():
        path = path / "best.pt"
    if not path.is_file():
        raise CapsprepError(f"--init-from {given}: no checkpoint there (a run dir with a best.pt, or a .pt file)")
    return path


def open_source(given: str | Path, parts: str, keep_standardisation: bool) -> Source:
    """The source checkpoint, loaded weights-only; refused in one line when it is not one."""
    if parts not in PARTS:
        raise CapsprepError(f"--init-parts must be one of {', '.join(PARTS)}; got {parts!r}")
    path = checkpoint_path(given)
    ck = checkpoint.load(path)
    model = config_from_dict(ck["config"]).model
    if ck.get("pretrain_map") and (parts != "encoder" or keep_standardisation):
        # its statistics buffers are the init's (mean 0, std 1): it never saw a state, so there is none to keep
        raise CapsprepError(f"--init-from {path}: it is a pretrain-map run, whose map encoder alone was trained on "
                            f"no states: --init-parts encoder, without --keep-standardisation")
    std = ck.get("standardisation") or {}
    mean = np.asarray(std["mean"], np.float32) if "mean" in std else _buffer(ck["model"], "state_mean")
    scale = np.asarray(std["std"], np.float32) if "std" in std else _buffer(ck["model"], "state_std")
    if keep_standardisation and (mean is None or scale is None):
        raise CapsprepError(f"--keep-standardisation: {path} does not record the statistics its states were "
                            f"standardised with (a run from before they were recorded): refit them (drop the flag)")
    if keep_standardisation:
        mean, scale = StatesConfig().checked(mean, scale, f"--keep-standardisation: {path}")
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    record = {"path": str(path.resolve()), "sha256": digest, "epoch": int(ck.get("epoch", -1)),
              "model": model.name, "layer_names": list(model.layer_names), "parts": parts,
              "standardisation": "kept" if keep_standardisation else "refit",
              "trained_on": ck.get("splits", {}), "store_ids": ck.get("store_ids", {}),
              "source_init_from": ck.get("init_from"), "pretrain_map": ck.get("pretrain_map")}
    return Source(path, ck["model"], model, mean, scale, record)


def _buffer(state: dict, name: str) -> np.ndarray | None:
    t = state.get(name)
    return None if t is None else t.numpy().astype(np.float32)


def keys_to_copy(model: torch.nn.Module, parts: str, keep_standardisation: bool) -> list[str]:
    """The state_dict keys of `model` that come from the source: every one ("all"), or the map encoder's."""
    keys = list(model.state_dict())
    if parts == "encoder":
        prefix = _encoder_prefix(model)
        keys = [k for k in keys if k.startswith(prefix)]
    if not keep_standardisation:
        keys = [k for k in keys if k not in STANDARDISATION]
    return keys


def _encoder_prefix(model: torch.nn.Module) -> str:
    enc = model.map_encoder()
    if enc is None:
        raise CapsprepError(f"--init-parts encoder: --model {model.cfg.name} has no map encoder")
    return next(name for name, m in model.named_modules() if m is enc) + "."


def check(source: Source, model: torch.nn.Module, cfg: ModelConfig, keys: list[str]) -> None:
    """Refuse, in one line that names it, a source that does not fit: another model (whole-model init), other
    layers (a map encoder reads its store's channels by name), or a tensor of another shape."""
    if source.record["parts"] == "all" and source.model.name != cfg.name:
        raise CapsprepError(f"--init-from {source.path}: it is a {source.model.name!r} model, this run trains "
                            f"{cfg.name!r} (--init-parts encoder copies only the map encoder)")
    if model.reads_layers and tuple(source.model.layer_names) != tuple(cfg.layer_names):
        raise CapsprepError(f"--init-from {source.path}: its model read the layers {','.join(source.model.layer_names)}"
                            f"; this run's store holds {','.join(cfg.layer_names)}")
    missing = [k for k in keys if k not in source.state]
    if missing:
        raise CapsprepError(f"--init-from {source.path}: it has no {missing[0]} ({len(missing)} of the {len(keys)} "
                            f"tensors to copy are missing: a {source.model.name!r} model has no such part)")
    mine = model.state_dict()
    for k in keys:
        if tuple(source.state[k].shape) != tuple(mine[k].shape):
            raise CapsprepError(f"--init-from {source.path}: other shapes: {k} is {list(source.state[k].shape)} "
                                f"there and {list(mine[k].shape)} here (another hidden size, modes or layer count)")


def apply(source: Source, model: torch.nn.Module, cfg: ModelConfig, keep_standardisation: bool) -> dict:
    """Copy the chosen tensors into `model` (checked first); the others keep their init. Returns the record."""
    keys = keys_to_copy(model, source.record["parts"], keep_standardisation)
    check(source, model, cfg, keys)
    with torch.no_grad():
        mine = model.state_dict()
        for k in keys:
            mine[k].copy_(source.state[k])
    return {**source.record, "tensors": len(keys)}


def describe(record: dict) -> str:
    """One line of a run's origin (`capstrain summary`)."""
    trained = record.get("trained_on") or {}
    on = f", trained on {trained['train']}" if trained.get("train") else ""
    return (f"initialised from {record['path']} (epoch {record['epoch']}, {record['model']}{on}): "
            f"{record['parts']} ({record.get('tensors', '?')} tensors), standardisation {record['standardisation']}")
