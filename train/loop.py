"""Training loop: J = alpha * MAE + beta * MSE, Adam, step-wise learning rate, exact resume."""

from __future__ import annotations

import dataclasses
import json
import random
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from pipeline.errors import CapsprepError
from pipeline.store.atomic import write_text
from pipeline.store.readers import read_rows

from . import checkpoint
from .data import ShardStream, SplitData, loader
from .distributed import World, gather, local_batch, setup, wrap
from .health import dead_reason, format_health, measure, no_gradient
from .metrics import ade_fde
from .model import ModelConfig, get_model, reads_images, starts_at_constant_velocity
from .splits import resolve as resolve_splits


@dataclass(frozen=True)
class TrainConfig:
    """Defaults: the paper's profile (Adam 5e-4, x0.1 at epochs 5 and 20, 70 epochs, MAE + MSE)."""

    profile: str = "paper"
    epochs: int = 70
    lr: float = 5e-4
    encoder_lr_scale: float = 1.0  # [ours] the map encoder's lr relative to the rest of the network
    milestones: tuple[int, ...] = (5, 20)
    gamma: float = 0.1
    batch_size: int = 64  # [ours]: the paper does not give it
    alpha: float = 1.0
    beta: float = 1.0
    seed: int = 0
    # None: the version's roles (train / train_val for trainval; mini_train / "holdout" for mini)
    train_split: str | None = None
    val_split: str | None = None  # a split name, or "holdout": whole scenes held out of train_split
    holdout_frac: float = 0.2
    workers: int = 0
    buffer: int = 512
    max_train_samples: int | None = None
    # A seeded subset of the validation split (None: all of it), so that a short run's validation is as
    # small as its training. Selection only: the test split is always scored whole.
    max_val_samples: int | None = None
    train_fraction: float = 1.0  # [ours] a seeded random share of the training rows (the low-data table)
    # [ours] train (and select the checkpoint) only on the scenes of these maps; () = every map.
    # The cross-map table trains on one map and tests on the other.
    train_maps: tuple[str, ...] = ()
    include_flagged: bool = False
    augment: bool = False  # [ours] random rotations by k*90 deg and mirrors of each training sample
    augment_group: str = "d4"  # [ours] with augment: "d4" (rotations and mirrors) or "rotations" (no mirrors)
    # Stop after the first epoch when the map code is dead (no spread over a batch, or zeroing the
    # map leaves the prediction where it was): training on would only fit a states-only LSTM.
    check_map_path: bool = True
    model: ModelConfig = field(default_factory=ModelConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


PROFILES = {
    "paper": TrainConfig(),
    # CPU demo (the embedded dataset: 48 min on one shared core, less alone): Capsule_1 (the map of the current step)
    # trains ~8x faster than Capsule_rho; lr 1e-3 beat 5e-4 at every horizon in 10 epochs, and 14
    # epochs beat 10. The [ours] options were chosen on real recordings (docs/real-data.md: drone
    # recordings of 4 intersections and roundabouts, val ADE/FDE@6s, 4 epochs, seed 0):
    # - the agent's frame and a zero decoder on the constant-velocity prior (the untrained model is
    #   constant velocity, and best.pt's first candidate): 2.54 / 6.19 -> 2.45 / 6.13, ADE@1s 0.29 -> 0.12;
    # - no augmentation: D4 cost 2.45 -> 2.52 in the agent frame and 2.54 -> 2.88 in the global one
    #   (rotations alone 2.65): real streets are not symmetric, and a mirror is the other side of the road;
    # - z standardised over the batch: the paper's z loses the map's spread (docs/decisions.md);
    # - map dropout 0.5 (half the training samples see no map code): with 10 % / 25 % of the training
    #   samples 3.18 -> 3.00 / 2.88 -> 2.72 (the map model memorised its few streets), at the full
    #   budget 2.32 / 5.87 -> 2.31 / 5.90 (14 epochs): the same within a seed's noise.
    "quick": TrainConfig(profile="quick", epochs=14, lr=1e-3, milestones=(8, 12), batch_size=32, augment=False,
                         model=ModelConfig(maps_of="last", z_norm="batch", prior="cv", frame="agent",
                                           decoder_init="zero", map_dropout=0.5)),
    # `capstrain tables` on 2 cores: the quick profile's optimiser and its earlier [ours] options (D4
    # augmentation; each row sets its frame and decoder init), under which the tables were measured, the same
    # few epochs for every row, so that ResNet-50_rho (~10 samples/s, 18 min) fits with the other rows:
    # 36 rows in ~2.7 h (Table II's ResNet-50 rows ~9 min each). The rows set the model; a GPU takes `--profile paper`.
    "cpu": TrainConfig(profile="cpu", epochs=4, lr=1e-3, milestones=(3,), batch_size=32, augment=True,
                       model=ModelConfig(maps_of="last", z_norm="batch", prior="cv")),
}


def config_from_dict(d: dict) -> TrainConfig:
    d = dict(d)
    d["model"] = ModelConfig(**d["model"])  # older checkpoints lack newer fields: their defaults apply
    d["milestones"] = tuple(d["milestones"])
    d["train_maps"] = tuple(d.get("train_maps", ()))
    return TrainConfig(**d)


def batch_loss(model, layers: torch.Tensor, states: torch.Tensor, target: torch.Tensor,
               cfg: TrainConfig | None = None):
    """The model's training loss with the run's J weights, 1 and 1 without a run (MTP and CoverNet: the
    devkit's own losses)."""
    return model.training_loss(layers, states, target, *((1.0, 1.0) if cfg is None else (cfg.alpha, cfg.beta)))


def _subset(data: SplitData, n: int | None, seed: int, fraction: float = 1.0) -> np.ndarray:
    if fraction < 1.0:
        n = min(n or len(data.rows), max(1, int(round(fraction * len(data.rows)))))
    if n is None or n >= len(data.rows):
        return data.rows
    return np.sort(np.random.default_rng(seed).choice(data.rows, size=n, replace=False))


def train_one_epoch(model, opt, stream: ShardStream, cfg: TrainConfig, epoch: int, run_dir: Path,
                    progress: bool = True, world: World | None = None, step=None) -> dict:
    """One pass over this process's shards. `step`: (the loss as a module, its uneven-inputs context)
    from `distributed.wrap` (made here for one process)."""
    from tqdm import tqdm

    world = world or World()
    loss_of, join = step or wrap(model, lambda m, x, s, y: batch_loss(m, x, s, y, cfg), world)
    model.train()
    stream.set_epoch(epoch)
    total, n, t0 = 0.0, 0, time.perf_counter()
    dev = world.device
    with tqdm(total=len(stream), desc=f"epoch {epoch + 1}/{cfg.epochs}", unit="sample",
              disable=not progress or None, leave=False) as bar, join():
        for rows, layers, states, target in loader(stream, local_batch(cfg.batch_size, world), cfg.workers):
            loss = loss_of(layers.to(dev).float() / 255.0, states.to(dev), target.to(dev))
            if not torch.isfinite(loss):  # this rank stops; torchrun then stops the others
                bad = run_dir / (f"nonfinite_batch.rank{world.rank}.json" if world.on else "nonfinite_batch.json")
                write_text(bad, json.dumps({"epoch": epoch, "rows": rows.tolist()}))
                raise CapsprepError(f"non-finite loss at epoch {epoch + 1}: batch rows saved to {bad}")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(rows)
            n += len(rows)
            bar.update(len(rows) * world.size)  # the others' share is about the same
            bar.set_postfix(loss=f"{total / n:.3f}", sps=f"{world.size * n / (time.perf_counter() - t0):.0f}")
    dt = time.perf_counter() - t0
    n_all, loss_sum = gather(world, np.array([n]), np.array([total]))
    return {"train_loss": float(loss_sum.sum() / max(n_all.sum(), 1)), "train_samples": int(n_all.sum()),
            "train_samples_per_s": float(n_all.sum() / dt)}


@torch.no_grad()
def predict(model, stream: ShardStream, batch_size: int, workers: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Predictions [N, tau, 2] for the stream's rows (the most likely mode), in ascending row order."""
    rows, trajs, probs = predict_modes(model, stream, batch_size, workers)
    return rows, most_likely(trajs, probs)


def most_likely(trajs: np.ndarray, probs: np.ndarray) -> np.ndarray:
    """Each row's most probable trajectory [N, tau, 2] of trajectories [N, K, tau, 2] with probabilities [N, K]."""
    return trajs[np.arange(len(trajs)), probs.argmax(1)]


@torch.no_grad()
def predict_modes(model, stream: ShardStream, batch_size: int, workers: int = 0, top: int = 25,
                  min_ade: bool = False):
    """(rows, trajectories [N, K, tau, 2], probabilities [N, K]) in ascending row order (K = 1: probability 1).

    At most the `top` most likely modes are kept, most likely first (the challenge takes 25; CoverNet has
    hundreds). `min_ade` adds a 4th item: each row's ADE of its closest mode over *all* modes."""
    model.eval()
    dev = next(model.parameters()).device
    rows, trajs, probs, best = [], [], [], []
    for r, layers, states, target in loader(stream, batch_size, workers):
        t, logits = model.forward_modes(layers.to(dev).float() / 255.0, states.to(dev))
        t = t.cpu()
        p = torch.ones(len(r), 1) if logits is None else torch.softmax(logits.cpu(), 1)
        if min_ade:
            best.append((t - target[:, None]).norm(dim=-1).mean(-1).min(1).values.numpy())
        if p.shape[1] > top:
            p, idx = p.topk(top, dim=1)
            t = t[torch.arange(len(r))[:, None], idx]
        trajs.append(t.numpy())
        probs.append(p.numpy())
        rows.append(r.numpy())
    if not rows:  # a rank dealt no shard of a small split adds nothing, and still takes part in the gather
        k = min(model.cfg.modes, top)
        empty = (np.zeros(0, np.int64), np.zeros((0, k, model.cfg.future_steps, 2), np.float32),
                 np.zeros((0, k), np.float32))
        return (*empty, np.zeros(0, np.float32)) if min_ade else empty
    rows_a = np.concatenate(rows)
    order = np.argsort(rows_a)
    out = rows_a[order], np.concatenate(trajs)[order], np.concatenate(probs)[order]
    return (*out, np.concatenate(best)[order]) if min_ade else out


def param_groups(model, cfg: TrainConfig) -> list[dict]:
    enc = getattr(model, "encoder", None)
    if enc is None or cfg.encoder_lr_scale == 1.0:
        return [{"params": list(model.parameters())}]
    ids = {id(p) for p in enc.parameters()}
    return [{"params": [p for p in model.parameters() if id(p) not in ids]},
            {"params": list(enc.parameters()), "lr": cfg.lr * cfg.encoder_lr_scale}]


def health_batch(data: SplitData, n: int = 64, rows: np.ndarray | None = None) -> tuple[torch.Tensor, torch.Tensor,
                                                                                      torch.Tensor]:
    """A fixed batch (the first n of `rows`, by default the split's used rows) to measure the map path's health on."""
    probe = ShardStream(data, shuffle=False, buffer=0, rows=(data.rows if rows is None else rows)[:n])
    _, layers, states, target = next(iter(loader(probe, n)))
    return layers.float() / 255.0, states, target


def _validate(model, stream: ShardStream, true: np.ndarray, cfg: TrainConfig, world: World):
    """ADE / FDE at 1-6 s of the model on the selection split; every rank scores all of it."""
    rows, pred = predict(model, stream, 2 * local_batch(cfg.batch_size, world), cfg.workers)
    rows, pred = gather(world, rows, pred)
    return ade_fde(pred[np.argsort(rows)], true)


def _health(model, probe, cfg: TrainConfig, when: str, progress: bool) -> dict:
    rec = measure(model, *probe, (cfg.alpha, cfg.beta))
    if progress:
        print(f"health {when}:\n  " + format_health(rec).replace("\n", "\n  "), flush=True)
    return rec


def targets_of(data: SplitData, rows: np.ndarray) -> np.ndarray:
    return _array_rows(data, "target", rows)


def raw_states_of(data: SplitData, rows: np.ndarray) -> np.ndarray:
    """Raw (unstandardised, unaugmented) states [len(rows), T, 5] of the rows."""
    return _array_rows(data, "states", rows)


def _array_rows(data: SplitData, name: str, rows: np.ndarray) -> np.ndarray:
    import zarr

    grp = zarr.open_group(data.path, mode="r")
    return read_rows(grp, name, 0, grp[name].shape[0])[rows]


def _resume_from(last: Path, device) -> dict:
    """last.pt, or one line saying what to do when it is damaged (best.pt, when sound, is a way back)."""
    try:
        return checkpoint.load(last, map_location=device)
    except checkpoint.DamagedCheckpoint as e:
        best = checkpoint.sound(last.with_name("best.pt"))
        way = (f"{last.with_name('best.pt')} is sound (epoch {best['epoch']}): copy it over last.pt to resume from "
               f"there, or start afresh in a new --run-dir" if best is not None else
               "no sound best.pt beside it: start afresh in a new --run-dir")
        raise checkpoint.DamagedCheckpoint(f"{e}; {way}") from None


def _metrics_upto(log: Path, epoch: int) -> None:
    """Keep only the metrics lines of epochs <= `epoch` (a resumed run redoes the later ones)."""
    if not log.is_file():
        return
    keep = []
    for line in log.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:  # a line cut by a kill
            continue
        if rec.get("epoch", 0) <= epoch:
            keep.append(line)
    write_text(log, "".join(k + "\n" for k in keep))


def _rng_state() -> dict:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}


def _set_rng(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


def fit(out, run_dir, cfg: TrainConfig, resume: bool = False, progress: bool = True,
        stop_after: int | None = None) -> dict:
    """Train on cfg.train_split, validate each epoch on cfg.val_split, keep the best checkpoint by ADE@6s.

    `stop_after` ends the run after that many epochs of this call (the checkpoint allows resuming).
    Under torchrun every process runs this (`distributed.py`): each trains on its deal of the shards,
    validation is gathered from all, and only rank 0 writes.
    """
    world = setup()
    try:
        return _fit(out, Path(run_dir), cfg, resume, progress and world.main, stop_after, world)
    finally:
        from .distributed import teardown

        teardown()


def _fit(out, run_dir: Path, cfg: TrainConfig, resume: bool, progress: bool, stop_after: int | None,
         world: World) -> dict:
    cfg, train_data, val_data, split_record = resolve_splits(out, cfg)
    local_batch(cfg.batch_size, world)  # fails here, before any work, when it does not split
    writes = world.main
    run_dir.mkdir(parents=True, exist_ok=True)
    _seed(cfg.seed)
    model = get_model(cfg.model)
    for data in (train_data, val_data):
        check_layers(model, data, cfg.model)
    model.prepare()
    train_stream = ShardStream(train_data, cfg.seed, cfg.buffer, augment=cfg.augment and cfg.augment_group,
                               ranks=(world.rank, world.size), images=reads_images(cfg.model),
                               rows=_subset(train_data, cfg.max_train_samples, cfg.seed, cfg.train_fraction))
    if train_data.source == "render":  # what the states arrive standardised with (and the agent frame's own)
        model.set_standardisation(train_stream.mean, train_stream.std, centre=train_stream.centre,
                                  raw_states=raw_states_of(train_data, train_stream.rows))
    model.to(world.device)
    opt = torch.optim.Adam(param_groups(model, cfg), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, milestones=list(cfg.milestones), gamma=cfg.gamma)
    last = run_dir / "last.pt"
    start, best, rng = _restore(last, model, opt, sched, cfg, world, progress) if resume else (0, float("inf"), None)
    if not resume and last.is_file():
        raise CapsprepError(f"{run_dir} already holds a run: pass --resume to continue it or choose another --run-dir")
    split_record["stats"] = {k: train_data.attrs["stats"].get(k) for k in ("computed_on", "tracks_hash")}
    if writes:
        write_text(run_dir / "config.json", json.dumps(cfg.to_dict(), indent=2))
        write_text(run_dir / "splits.json", json.dumps(split_record, indent=2))

    step = wrap(model, lambda m, x, s, y: batch_loss(m, x, s, y, cfg), world)
    val_rows = _subset(val_data, cfg.max_val_samples, cfg.seed)
    val_stream = ShardStream(val_data, cfg.seed, buffer=0, shuffle=False, ranks=(world.rank, world.size),
                             rows=val_rows, images=reads_images(cfg.model))
    val_true = targets_of(val_data, val_rows)
    # The health probe is part of validation: at most 64 of the rows validated on (the first 64 by default).
    probe = tuple(t.to(world.device) for t in health_batch(val_data, 64, val_rows))
    health_path = run_dir / "health.json"
    health = json.loads(health_path.read_text()) if resume and health_path.is_file() else {}
    if start == 0:
        health["init"] = _health(model, probe, cfg, "at init", progress)
        if writes:
            write_text(health_path, json.dumps(health, indent=2))
    def checkpoint_of(epoch: int, best: float) -> dict:
        return {"model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                "epoch": epoch, "config": cfg.to_dict(), "rng": _rng_state(), "best_ade6": best,
                "store_ids": {"train": train_data.attrs["store_id"], "val": val_data.attrs["store_id"]},
                "splits": split_record, "world_size": world.size}

    if start == 0 and starts_at_constant_velocity(cfg.model):
        # [ours] The untrained model is constant velocity: it is the first candidate for best.pt, so that
        # a run whose epochs all validate worse (few samples) keeps constant velocity instead.
        ade, fde = _validate(model, val_stream, val_true, cfg, world)
        best = float(ade[-1])
        if writes:
            checkpoint.save(run_dir / "best.pt", checkpoint_of(0, best))
        if progress:
            print(f"epoch   0 (constant velocity: cv prior, zero decoder) val ADE@6s {ade[-1]:.2f} FDE@6s "
                  f"{fde[-1]:.2f}  *best", flush=True)
    log = run_dir / "metrics.jsonl"
    if writes:
        _metrics_upto(log, start)
    history = []
    end = cfg.epochs if stop_after is None else min(cfg.epochs, start + stop_after)
    if rng is not None:  # last: the setup above draws from them too (a DataLoader draws a seed per iteration)
        _set_rng(rng)
    for epoch in range(start, end):
        t0 = time.perf_counter()
        rec = {"epoch": epoch + 1, "lr": opt.param_groups[0]["lr"]}
        rec.update(train_one_epoch(model, opt, train_stream, cfg, epoch, run_dir, progress, world, step))
        sched.step()
        ade, fde = _validate(model, val_stream, val_true, cfg, world)
        rec.update({"val_ade": ade.tolist(), "val_fde": fde.tolist(), "seconds": time.perf_counter() - t0})
        if world.on:
            rec["world_size"] = world.size
        if epoch == 0:
            health["epoch_1"] = rec["health"] = _health(model, probe, cfg, "after epoch 1", progress)
            if writes:
                write_text(health_path, json.dumps(health, indent=2))
            _refuse_dead(rec["health"], cfg, health_path)
        elif model.reads_layers:  # the map path, watched every epoch (one batch)
            h = _health(model, probe, cfg, "", progress=False)
            rec["health"] = {k: h[k] for k in ("z_norm", "z_spread", "map_effect_m")}
        improved = ade[-1] < best
        best = min(best, float(ade[-1]))
        ck = checkpoint_of(epoch + 1, best)
        # Metrics, then best, then last: a kill between any two leaves last.pt one epoch behind,
        # and the resumed run redoes that epoch (deterministically) and rewrites the others.
        if writes:
            with open(log, "a") as f:
                f.write(json.dumps(rec) + "\n")
            if improved:
                checkpoint.save(run_dir / "best.pt", ck)
            checkpoint.save(last, ck)
        history.append(rec)
        if progress:
            print(_epoch_line(rec, cfg.epochs, improved), flush=True)
    return {"history": history, "best_ade6": best, "model": model}


def _seed(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)


def _restore(last: Path, model, opt, sched, cfg: TrainConfig, world: World,
             progress: bool) -> tuple[int, float, dict]:
    """--resume: model, optimiser and schedule from last.pt; (epochs done, best val ADE@6s, the generators'
    states, to be set just before the next epoch: anything drawn in between would shift map dropout's draws)."""
    if not last.is_file():
        raise CapsprepError(f"--resume: no checkpoint {last}")
    ck = _resume_from(last, world.device)
    if config_from_dict(ck["config"]).to_dict() != cfg.to_dict():  # fields added since: their defaults
        raise CapsprepError(f"--resume: {last} was trained with another config (profile "
                            f"{ck['config'].get('profile')}); use a new --run-dir or the same options")
    model.load_state_dict(ck["model"])
    opt.load_state_dict(ck["optimizer"])
    sched.load_state_dict(ck["scheduler"])
    if progress and ck.get("world_size", 1) != world.size:
        print(f"resuming a run of {ck.get('world_size', 1)} process(es) on {world.size}: the same global batch, "
              f"the shards dealt anew", flush=True)
    return ck["epoch"], ck["best_ade6"], ck["rng"]


def _refuse_dead(health: dict, cfg: TrainConfig, health_path: Path) -> None:
    """Stop a run whose network (or map path, unless told not to check it) is dead after its first epoch."""
    stuck = no_gradient(health)
    if stuck:
        raise CapsprepError(f"the network is dead after epoch 1: {stuck}; figures in {health_path}")
    reason = dead_reason(health)
    if reason and cfg.check_map_path:
        raise CapsprepError(f"the map path is dead after epoch 1: {reason} (routing {cfg.model.routing!r}); "
                            f"figures in {health_path}")


def _epoch_line(rec: dict, epochs: int, improved: bool) -> str:
    h = rec.get("health", {})
    return (f"epoch {rec['epoch']:>3}/{epochs} loss {rec['train_loss']:.3f} ({rec['train_samples_per_s']:.0f} "
            f"samples/s) val ADE@6s {rec['val_ade'][-1]:.2f} FDE@6s {rec['val_fde'][-1]:.2f}"
            + (f" | z spread {h['z_spread']:.3g}, map moves it {h['map_effect_m']:.3g} m" if "z_spread" in h else "")
            + ("  *best" if improved else ""))


def load_model(path: Path):
    path = Path(path)
    if not path.is_file():
        raise CapsprepError(f"checkpoint {path} is missing: run `capstrain fit` first")
    try:
        ck = checkpoint.load(path)
    except checkpoint.DamagedCheckpoint as e:
        raise checkpoint.DamagedCheckpoint(f"{e}: restore it from a copy, or train the run again (`capstrain fit "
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


def check_layers(model, data: SplitData, cfg: ModelConfig) -> None:
    """A map model needs the store's layers to be the ones it was built for (its input channels)."""
    have = list(data.attrs.get("layer_names", []))
    if model.reads_layers and len(have) != cfg.layers:
        raise CapsprepError(f"--model {cfg.name} reads {cfg.layers} layers; {data.path} has {len(have)} "
                            f"({', '.join(have) or 'none'}): render it again with the default layers")
