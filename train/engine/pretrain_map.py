"""`capstrain pretrain-map`: the map encoder pretrained on map crops alone, with no trajectory (issue 37).

A masked reconstruction. Each crop is turned as the predictor turns its chunks (heading-up in the agent frame),
a share of its 8 x 8 px patches is hidden, and the encoder's code, normalised as the predictor normalises it,
must give back the whole crop's map layers through a small decoder (BCE per pixel). The agent's box is never
hidden and never scored: it is the same car in every crop.

The run dir holds `best.pt`, a checkpoint of the whole predictor (the encoder pretrained, every other tensor at
its init, the decoder beside it), which `fit --init-from RUN --init-parts encoder` takes; `metrics.jsonl`, one
line an epoch (the held-out crops' BCE against the per-pixel mean's, and each layer's IoU); `pretrain.json`.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.layers import AGENT
from capsprep.pipeline.progress import bar
from capsprep.pipeline.store import layout
from capsprep.pipeline.store.atomic import append_text, write_text
from capsprep.pipeline.store.lock import output_lock
from capsprep.train.config import PROFILES, ModelConfig, PretrainMapConfig, RuntimeConfig
from capsprep.train.data.crops import Crops, open_crops
from capsprep.train.engine import checkpoint
from capsprep.train.engine import device as devices
from capsprep.train.models.frame import heading_up
from capsprep.train.models.registry import get_model

MARKER = "pretrain.json"  # a run dir of pretrain-map's: the only non-empty folder it writes into


class MapDecoder(nn.Module):
    """z [B, hidden] -> logits [B, L, 64, 64]: Linear to 64 x 8 x 8, then three transposed convolutions."""

    def __init__(self, hidden: int, layers: int):
        super().__init__()
        self.fc = nn.Sequential(nn.Linear(hidden, 64 * 8 * 8), nn.ELU())
        self.up = nn.Sequential(nn.ConvTranspose2d(64, 32, 4, 2, 1), nn.ELU(), nn.ConvTranspose2d(32, 16, 4, 2, 1),
                                nn.ELU(), nn.ConvTranspose2d(16, layers, 4, 2, 1))

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.up(self.fc(z).reshape(-1, 64, 8, 8))


def patch_mask(b: int, px: int, patch: int, ratio: float, gen: torch.Generator) -> torch.Tensor:
    """[B, 1, px, px] of 1 (seen) and 0 (hidden): round(ratio x cells) of each crop's patch cells hidden."""
    g = px // patch
    cells, k = g * g, int(round(ratio * g * g))
    keep = torch.ones(b, cells)
    if k:
        keep.scatter_(1, torch.rand(b, cells, generator=gen).argsort(1)[:, :k], 0.0)
    return keep.reshape(b, 1, g, g).repeat_interleave(patch, 2).repeat_interleave(patch, 3)


def as_seen(model, layers: np.ndarray, yaw: np.ndarray, centre: torch.Tensor) -> torch.Tensor:
    """Crops [B, L, P, P] uint8 -> [B, L, P, P] in [0, 1] on `centre`'s device, turned heading-up when the model's
    frame is the agent's."""
    dev = centre.device
    x = torch.from_numpy(layers).to(dev).float() / 255.0
    if model.cfg.frame == "agent":
        x = heading_up(x[:, None], torch.from_numpy(yaw).to(dev), centre)[:, 0].clamp(0.0, 1.0)  # bilinear's rounding
    return x


def reconstruct(model, head: nn.Module, x: torch.Tensor, mask: torch.Tensor, agent: int | None) -> torch.Tensor:
    """Logits of the map layers of crops `x` [B, L, P, P] seen through `mask` (the agent's channel is never hidden)."""
    seen = x * mask
    if agent is not None:
        seen[:, agent] = x[:, agent]
    return head(model._normalise(model.encoder(seen)))


def iou(logits: torch.Tensor, target: torch.Tensor) -> list[float | None]:
    """Each layer's intersection over union at p = 0.5; None for a layer no crop holds (a map without walkways)."""
    pred, true = logits > 0, target > 0.5
    inter = (pred & true).sum((0, 2, 3)).float()
    union = (pred | true).sum((0, 2, 3)).float()
    held = true.sum((0, 2, 3))
    return [round(float(i / u), 4) if h else None for i, u, h in zip(inter, union, held)]


def _check_run_dir(run_dir: Path) -> None:
    theirs = [p for p in run_dir.iterdir() if p != layout.locks(run_dir)] if run_dir.is_dir() else []
    if theirs and not (run_dir / MARKER).is_file():
        raise CapsprepError(f"--run-dir {run_dir} holds files of another kind: give pretrain-map a new folder "
                            f"(it replaces only an earlier pretrain-map's)")


def split_crops(n: int, val: int, max_train: int | None, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train rows, held-out rows), seeded: `val` held out (at most half), then at most `max_train` of the rest."""
    if n < 4:
        raise CapsprepError(f"{n} crops are too few to pretrain on (at least 4: two to train on, two held out)")
    perm = np.random.default_rng(seed).permutation(n)
    k = min(val, n // 2)
    train = perm[k:] if max_train is None else perm[k:k + max_train]
    return np.sort(train), np.sort(perm[:k])


def pretrain_map(crops_path, run_dir, cfg: PretrainMapConfig, progress: bool = True,
                 runtime: RuntimeConfig = RuntimeConfig()) -> dict:
    """Pretrain the profile's map encoder on the crops, on `runtime`'s device and precision; write the run dir.
    Returns the summary."""
    t0 = time.perf_counter()
    dev = devices.resolve(runtime.device)
    precision = devices.check_precision(runtime.precision, dev)
    devices.prepare(dev)
    run_dir = Path(run_dir)
    _check_run_dir(run_dir)
    crops = open_crops(crops_path)  # checked before the run dir is touched
    with output_lock(run_dir, "pretrain-map"):  # as fit's: two runs into one folder would interleave its files
        _check_run_dir(run_dir)  # again under the lock: another pretrain-map may have written it meanwhile
        return _pretrain(crops, run_dir, cfg, progress, dev, precision, t0)


def _pretrain(crops: Crops, run_dir: Path, cfg: PretrainMapConfig, progress: bool, dev: torch.device,
              precision: str, t0: float) -> dict:
    mcfg = model_config(cfg.profile, crops)
    torch.manual_seed(cfg.seed)
    model = get_model(mcfg)
    if model.map_encoder() is None:
        raise CapsprepError(f"--profile {cfg.profile}: its model {mcfg.name!r} has no map encoder to pretrain")
    agent = crops.layer_names.index(AGENT) if AGENT in crops.layer_names else None
    train_rows, val_rows = split_crops(len(crops.layers), cfg.val_crops, cfg.max_crops, cfg.seed)
    scored, empty = scored_layers(crops, train_rows)
    if progress and empty:
        print(f"pretrain-map: {', '.join(empty)}: no pixel in any training crop (the maps have none): read by "
              f"the encoder, not reconstructed or scored", flush=True)
    model.to(dev)
    head = MapDecoder(mcfg.hidden, len(scored)).to(dev)
    centre = torch.tensor(crops.centre_px, dtype=torch.float32).to(dev)
    scaler = devices.grad_scaler(dev, precision)
    if progress and len(val_rows) < cfg.val_crops:
        print(f"pretrain-map: --val-crops {cfg.val_crops} of {len(crops.layers)} crops: {len(val_rows)} held out "
              f"(at most half the crops), {len(train_rows)} to train on", flush=True)
    params = [*model.map_encoder().parameters(), *head.parameters()]
    opt = torch.optim.Adam(params, lr=cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed)
    # the held-out crops, their masks fixed, and the per-pixel mean of the training crops: the score of a code
    # that knows nothing of the crop it is given
    val_x = as_seen(model, crops.layers[val_rows], crops.yaw[val_rows], centre)
    val_mask = patch_mask(len(val_rows), val_x.shape[-1], cfg.patch_px, cfg.mask_ratio,
                          torch.Generator().manual_seed(cfg.seed + 1)).to(dev)
    prior = _pixel_mean(model, crops, train_rows, centre, scored).clamp(1e-4, 1 - 1e-4)
    prior_bce = float(F.binary_cross_entropy(prior.expand_as(val_x[:, scored]), val_x[:, scored]))
    run_dir.mkdir(parents=True, exist_ok=True)
    runtime_record = {"device": str(dev), "device_name": devices.describe(dev), "precision": precision}
    if progress:
        print(f"pretrain-map on {runtime_record['device_name']}, precision {precision}", flush=True)
    write_text(run_dir / MARKER, json.dumps({"crops": str(crops.path), "store_id": crops.store_id,
                                             "config": cfg.to_dict(), "runtime": runtime_record}, indent=1))
    write_text(run_dir / "metrics.jsonl", "")
    rng, best, history = np.random.default_rng(cfg.seed), None, []
    steps = -(-len(train_rows) // cfg.batch_size)
    for epoch in range(1, cfg.epochs + 1):
        model.train()
        head.train()
        order, total = rng.permutation(train_rows), 0.0
        with bar(steps, f"pretrain-map epoch {epoch}/{cfg.epochs}", "step", progress) as pb:
            for s in range(steps):
                rows = np.sort(order[s * cfg.batch_size:(s + 1) * cfg.batch_size])
                if len(rows) < 2:  # a batch norm needs two
                    continue
                x = as_seen(model, crops.layers[rows], crops.yaw[rows], centre)
                mask = patch_mask(len(rows), x.shape[-1], cfg.patch_px, cfg.mask_ratio, gen).to(dev)
                with devices.autocast(dev, precision):
                    loss = F.binary_cross_entropy_with_logits(reconstruct(model, head, x, mask, agent).float(),
                                                              x[:, scored])
                opt.zero_grad()
                scaler.scale(loss).backward()
                scaler.step(opt)
                scaler.update()
                total += float(loss) * len(rows)
                pb.update(1)
        model.eval()
        head.eval()
        with torch.no_grad():
            logits = torch.cat([reconstruct(model, head, val_x[i:i + 256], val_mask[i:i + 256], agent)
                                for i in range(0, len(val_x), 256)])
            val_bce = float(F.binary_cross_entropy_with_logits(logits, val_x[:, scored]))
        line = {"epoch": epoch, "train_bce": total / len(train_rows), "val_bce": val_bce,
                "val_bce_vs_pixel_mean": val_bce / prior_bce,
                "val_iou": dict(zip([crops.layer_names[i] for i in scored], iou(logits, val_x[:, scored])))}
        history.append(line)
        append_text(run_dir / "metrics.jsonl", json.dumps(line) + "\n")
        if best is None or val_bce < best["val_bce"]:
            best = line
            ck = _checkpoint(model, head, mcfg, cfg, crops, epoch, line, len(train_rows))
            checkpoint.save(run_dir / "best.pt", ck)
        if progress:
            print(f"pretrain-map epoch {epoch}: held-out BCE {val_bce:.4f} ({val_bce / prior_bce:.2f}x the per-pixel "
                  f"mean's), IoU " + ", ".join(f"{k} {'(empty)' if v is None else f'{v:.2f}'}"
                                        for k, v in line["val_iou"].items()), flush=True)
    return {"best": best, "history": history, "prior_bce": prior_bce, "train_crops": len(train_rows),
            "val_crops": len(val_rows), "path": run_dir / "best.pt", "elapsed": time.perf_counter() - t0}


def model_config(profile: str, crops: Crops) -> ModelConfig:
    """The profile's model, reading the crops' layers: what pretrain-map trains and `fit --init-from` takes."""
    return dataclasses.replace(PROFILES[profile].model, layer_names=crops.layer_names)


def scored_layers(crops: Crops, rows: np.ndarray) -> tuple[list[int], list[str]]:
    """The map layers to reconstruct (their indices) and the names of those left out: the agent's box, and a layer
    with no pixel in any of the training crops `rows` (the embedded maps have no dividers), which the per-pixel mean
    predicts exactly and the decoder could only learn to say nothing of. A crop set with no map pixel at all is
    refused."""
    present = np.zeros(len(crops.layer_names), bool)
    for i in range(0, len(rows), 4096):  # a block at a time: the crops may be gigabytes
        present |= crops.layers[np.sort(rows[i:i + 4096])].any(axis=(0, 2, 3))
    maps = [i for i, n in enumerate(crops.layer_names) if n != AGENT]
    scored = [i for i in maps if present[i]]
    if not scored:
        raise CapsprepError(f"{crops.path}: no map layer has a pixel in the training crops; nothing to reconstruct")
    return scored, [crops.layer_names[i] for i in maps if not present[i]]


def _pixel_mean(model, crops: Crops, rows: np.ndarray, centre: torch.Tensor, scored: list[int]) -> torch.Tensor:
    """[1, L_scored, P, P]: each pixel's mean coverage over the training crops, as the model sees them."""
    total = None
    for i in range(0, len(rows), 1024):
        x = as_seen(model, crops.layers[rows[i:i + 1024]], crops.yaw[rows[i:i + 1024]], centre)[:, scored].sum(0)
        total = x if total is None else total + x
    return (total / len(rows))[None]


def _checkpoint(model, head, mcfg, cfg: PretrainMapConfig, crops: Crops, epoch: int, line: dict, n: int) -> dict:
    """A checkpoint `fit --init-from` reads: the predictor's config and weights, and what pretrained them."""
    run_cfg = dataclasses.replace(PROFILES[cfg.profile], model=mcfg, seed=cfg.seed)
    return {"config": run_cfg.to_dict(), "model": model.state_dict(), "head": head.state_dict(), "epoch": epoch,
            "splits": {"train": f"{n} map crops of {', '.join(crops.maps)}"}, "store_ids": {"crops": crops.store_id},
            "pretrain_map": {"crops": str(crops.path), "store_id": crops.store_id, "config": cfg.to_dict(),
                             "val_bce": line["val_bce"], "val_bce_vs_pixel_mean": line["val_bce_vs_pixel_mean"],
                             "head_layers": list(line["val_iou"])}}  # what the head reconstructs, in its order
