"""`fit`: the training run in named steps (splits, model, optimiser, resume, health, epochs, checkpoints):
J = alpha * MAE + beta * MSE, Adam, step-wise learning rate, exact resume."""

from __future__ import annotations

import dataclasses
import json
import random
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.store import location
from capsprep.pipeline.store.atomic import append_text, write_text
from capsprep.pipeline.store.readers import current_version_id, read_json
from capsprep.train.config import RuntimeConfig, TrainConfig, config_from_dict, window_note
from capsprep.train.data import mixture
from capsprep.train.data.selection import resolve as resolve_splits
from capsprep.train.data.stream import ShardStream, SplitData, load_split
from capsprep.train.engine import checkpoint, init_from
from capsprep.train.engine import device as devices
from capsprep.train.engine.checkpoint import check_trained_stores
from capsprep.train.engine.distributed import World, gather, local_batch, setup, teardown, wrap
from capsprep.train.engine.epoch import batch_loss, optimiser, param_groups, train_one_epoch
from capsprep.train.engine.health import dead_reason, format_health, health_batch, measure, no_gradient
from capsprep.train.engine.inference import predict, raw_states_of, targets_of
from capsprep.train.engine.pretrain_map import MARKER as PRETRAIN_MARKER
from capsprep.train.metrics import ade_fde
from capsprep.train.models.registry import check_layers, get_model, reads_images, starts_at_constant_velocity, store_of


def _subset(data: SplitData, n: int | None, seed: int, fraction: float = 1.0) -> np.ndarray:
    if fraction < 1.0:
        n = min(n or len(data.rows), max(1, int(round(fraction * len(data.rows)))))
    if n is None or n >= len(data.rows):
        return data.rows
    return np.sort(np.random.default_rng(seed).choice(data.rows, size=n, replace=False))


def _validate(model, stream: ShardStream, true: np.ndarray, cfg: TrainConfig, world: World):
    """ADE / FDE at 1-6 s of the model on the selection split, each row once: the ranks' shares are gathered and
    the padding that evens them out (`stream.deal`) is dropped."""
    rows, pred = predict(model, stream, 2 * local_batch(cfg.batch_size, world), _workers(cfg, world), world.device)
    rows, pred = gather(world, rows, pred)
    rows, first = np.unique(rows, return_index=True)  # ascending, each row once
    return ade_fde(pred[first], true)


def _workers(cfg: TrainConfig, world: World) -> int:
    """The DataLoader workers of the run: the config's, or the device's default (`device.default_workers`)."""
    return devices.default_workers(world.device) if cfg.workers is None else cfg.workers


def _health(model, probe, cfg: TrainConfig, when: str, progress: bool) -> dict:
    rec = measure(model, *probe, (cfg.alpha, cfg.beta))
    if progress:
        print(f"health {when}:\n  " + format_health(rec).replace("\n", "\n  "), flush=True)
    return rec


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
    """The generators' states as tensors and numbers (a checkpoint loads weights-only: no numpy arrays)."""
    kind, key, pos, has_gauss, cached = np.random.get_state()
    return {"torch": torch.get_rng_state(), "python": random.getstate(),
            "numpy": {"kind": kind, "key": torch.from_numpy(key.astype(np.int64)), "pos": int(pos),
                      "has_gauss": int(has_gauss), "cached_gaussian": float(cached)}}


def _set_rng(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n["kind"], n["key"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    random.setstate(state["python"])


def fit(out, run_dir, cfg: TrainConfig, resume: bool = False, progress: bool = True,
        stop_after: int | None = None, allow_changed_stores: bool = False,
        after_epoch: Callable[[], None] | None = None, runtime: RuntimeConfig = RuntimeConfig()) -> dict:
    """Train on cfg.train_split, validate each epoch on cfg.val_split, keep the best checkpoint by ADE@6s.

    `stop_after` ends the run after that many epochs of this call (the checkpoint allows resuming).
    A store rendered again while the run reads it stops the run (checked before and after every epoch);
    `allow_changed_stores` lets --resume continue on stores other than those its checkpoint was trained on.
    `after_epoch` runs once an epoch's files are written (the run dir's push to a bucket: `run_dir.py`).
    Under torchrun every process runs this (`distributed.py`): each trains on its deal of the shards,
    validation is gathered from all, and only rank 0 writes. `runtime`: the device and precision (the GPU when
    there is one, fp32 by default).
    """
    world = setup(runtime.device)
    try:
        precision = devices.check_precision(runtime.precision, world.device)
        return _fit(out, Path(run_dir), cfg, resume, progress and world.main, stop_after, world,
                    allow_changed_stores, after_epoch, precision)
    finally:
        teardown()


@dataclass
class Run:
    """One training run's parts, made once by `_fit` and read by its steps."""

    cfg: TrainConfig
    world: World
    dir: Path
    model: torch.nn.Module
    opt: torch.optim.Optimizer
    sched: torch.optim.lr_scheduler.LRScheduler
    train_data: SplitData
    val_data: SplitData
    split_record: dict
    train_stream: ShardStream
    val_stream: ShardStream | None = None
    val_true: np.ndarray | None = None
    probe: tuple = ()  # the health probe's (layers, states, target)
    health: dict = field(default_factory=dict)
    out: Path | str = Path(".")
    allow_changed_stores: bool = False
    after_epoch: Callable[[], None] | None = None
    init_record: dict | None = None  # where the weights came from (--init-from), in every checkpoint
    extras: list = field(default_factory=list)  # --also-train: (spec, OUT, split, weight, SplitData) each
    precision: str = "32"
    scaler: torch.amp.GradScaler | None = None  # fp16's loss scaler (a pass-through otherwise)
    best_epoch: int = 0  # best.pt's epoch (0: the start or the constant-velocity candidate): --patience counts from it

    @property
    def writes(self) -> bool:  # under torchrun only rank 0 writes
        return self.world.main

    def checkpoint(self, epoch: int, best: float) -> dict:
        return {"model": self.model.state_dict(), "optimizer": self.opt.state_dict(),
                "scheduler": self.sched.state_dict(), "epoch": epoch, "config": self.cfg.to_dict(),
                "rng": _rng_state(), "best_ade6": best, "best_epoch": self.best_epoch,
                "store_ids": self.store_ids(), "init_from": self.init_record,
                # what the states were standardised with: a run started from this one may keep it
                "standardisation": {"mean": self.train_stream.mean.tolist(), "std": self.train_stream.std.tolist()},
                "splits": self.split_record, "world_size": self.world.size,
                "scaler": self.scaler.state_dict() if self.scaler is not None and self.scaler.is_enabled() else None}

    def runtime_record(self) -> dict:
        """Where and how the run computes (config.json's "runtime"; not part of the recipe a resume compares)."""
        return {"device": self.world.device, "device_name": devices.describe(self.world.device),
                "precision": self.precision, "workers": _workers(self.cfg, self.world), "world_size": self.world.size}

    def store_ids(self) -> dict:
        """The version of the render store each role read (readers.version_id): what a resume and eval compare."""
        ids = {"train": self.train_data.versions["render"], "val": self.val_data.versions["render"]}
        if self.extras:
            ids["also_train"] = [data.versions["render"] for *_, data in self.extras]
        return ids

    def check_stores(self, when: str) -> None:
        """Stop when a store this run reads was rendered again since it was opened: its index, rows and statistics
        would no longer describe what the epochs read (a silent mix of two stores)."""
        stores = [("train", self.out, self.train_data), ("val", self.out, self.val_data),
                  *((f"--also-train {spec}", out, data) for spec, out, _, _, data in self.extras)]
        for role, out, data in stores:
            split = data.attrs["split"]
            for kind, opened in data.versions.items():
                now = current_version_id(out, split, kind)
                if now != opened:
                    stage = "render" if kind == "render" else "input-representation"
                    raise CapsprepError(
                        f"the {kind} store of {split} (the run's {role} split) changed under this run {when}: "
                        f"opened as {opened}, now {now or 'missing'} (`capsprep {stage}` ran again); this epoch is "
                        f"not saved: start a new --run-dir, or --resume --allow-changed-stores to go on with it")

    def validate(self, when: str) -> tuple[np.ndarray, np.ndarray]:
        """ADE / FDE at 1-6 s on the selection split; a score that is not finite stops the run, `when` saying
        where, before anything of it is written (the last good checkpoint stays)."""
        ade, fde = _validate(self.model, self.val_stream, self.val_true, self.cfg, self.world)
        if not (np.isfinite(ade).all() and np.isfinite(fde).all()):
            raise CapsprepError(f"non-finite validation score {when} (ADE@{len(ade)}s {ade[-1]}): the weights "
                                f"diverged; nothing of it is saved, the checkpoints in {self.dir} are the last good "
                                f"ones (try a lower --lr)")
        return ade, fde

    def save_health(self) -> None:
        if self.writes:
            write_text(self.dir / "health.json", json.dumps(self.health, indent=2))


def _fit(out, run_dir: Path, cfg: TrainConfig, resume: bool, progress: bool, stop_after: int | None,
         world: World, allow_changed_stores: bool = False, after_epoch: Callable[[], None] | None = None,
         precision: str = "32") -> dict:
    cfg, train_data, val_data, split_record = resolve_splits(out, cfg, store_of(cfg.model))
    local_batch(cfg.batch_size, world)  # fails here, before any work, when it does not split
    source = _init_source(cfg)
    if source is not None and cfg.keep_standardisation:  # the new split's states, standardised the source's way
        train_data, val_data = (dataclasses.replace(d, stats_mean=source.mean, stats_std=source.std)
                                for d in (train_data, val_data))
    run_dir.mkdir(parents=True, exist_ok=True)
    _seed(cfg.seed)
    extras = _also_train(cfg, train_data, val_data)
    model, train_stream, val_data = _model_and_stream(cfg, train_data, val_data, world, extras)
    opt = optimiser(param_groups(model, cfg), cfg)
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, milestones=list(cfg.milestones), gamma=cfg.gamma)
    run = Run(cfg, world, run_dir, model, opt, sched, train_data, val_data, split_record, train_stream,
              out=location.as_out(out), allow_changed_stores=allow_changed_stores, after_epoch=after_epoch,
              extras=extras, precision=precision, scaler=devices.grad_scaler(world.device, precision))
    start, best, rng = _start(run, resume, progress)
    note = window_note(cfg, train_data.attrs)
    if note and progress and world.main:
        print(note, file=sys.stderr, flush=True)
    if progress:
        rt = run.runtime_record()
        print(f"fit on {rt['device_name']}" + (f" x {world.size} processes" if world.on else "")
              + f", precision {precision}, {rt['workers']} DataLoader workers", flush=True)
    if start == 0 and source is not None:
        run.init_record = init_from.apply(source, model, cfg.model, cfg.keep_standardisation)
        if progress:
            print(init_from.describe(run.init_record), flush=True)
    _write_record(run)
    step = wrap(model, lambda m, x, s, y: batch_loss(m, x, s, y, cfg), world)
    _open_validation(run, resume)
    if start == 0:
        run.health["init"] = _health(model, run.probe, cfg, "at init", progress)
        run.save_health()
        if source is not None:
            best = _initial_candidate(run, progress, "initialised from " + str(source.path))
        elif starts_at_constant_velocity(cfg.model):
            best = _initial_candidate(run, progress, "constant velocity: cv prior, zero decoder")
    if run.writes:
        _metrics_upto(run_dir / "metrics.jsonl", start)
    end = cfg.epochs if stop_after is None else min(cfg.epochs, start + stop_after)
    if rng is not None:  # last: the setup above draws from them too (a DataLoader draws a seed per iteration)
        _set_rng(rng)
    history = []
    for epoch in range(start, end):
        if patience_spent(cfg.patience, epoch, run.best_epoch):
            if progress:
                print(f"stopped early after epoch {epoch}: no better val ADE@6s in {cfg.patience} epochs "
                      f"(--patience; the best is epoch {run.best_epoch})", flush=True)
            break
        rec, best, improved = _epoch(run, epoch, best, step, progress)
        history.append(rec)
        if progress:
            print(_epoch_line(rec, cfg.epochs, improved), flush=True)
    return {"history": history, "best_ade6": best, "model": model,
            "horizon_s": int(cfg.model.future_steps / cfg.model.hz)}


def patience_spent(patience: int, done: int, best_epoch: int) -> bool:
    """Whether early stopping ends the run before its next epoch: `done` epochs run, the best after `best_epoch`
    of them (0: the start, or the constant-velocity candidate), `patience` 0 never."""
    return patience > 0 and done - best_epoch >= patience


def _also_train(cfg: TrainConfig, train_data: SplitData, val_data: SplitData) -> list:
    """--also-train's stores: (spec, OUT, split, weight, its split standardised with the run's statistics) each,
    checked to fit the run's own store, and never the run's training or validation split again."""
    extras, seen = [], {train_data.attrs["store_id"]: "the run's training split",
                        val_data.attrs["store_id"]: "the run's validation split"}
    for spec in cfg.also_train:
        out, split, weight = mixture.parse_spec(spec)
        data = load_split(location.as_out(out), split, cfg.include_flagged)
        mixture.check_compatible(train_data, data, spec)
        mixture.samples_of(len(data.rows), weight, spec)  # a share that gives no sample is refused
        if data.attrs["store_id"] in seen:
            raise CapsprepError(f"--also-train {spec}: it is {seen[data.attrs['store_id']]} (each store once)")
        seen[data.attrs["store_id"]] = f"--also-train {spec}"
        extras.append((spec, out, split, weight, mixture.standardised_with(data, train_data.stats_mean,
                                                                           train_data.stats_std)))
    return extras


def _model_and_stream(cfg: TrainConfig, train_data: SplitData, val_data: SplitData, world: World,
                      extras: list = ()) -> tuple[torch.nn.Module, ShardStream, SplitData]:
    """The model, checked against every store and prepared from the training data, the training stream
    (whose statistics the model de-standardises with: one store's, or with --also-train a mixture), and the
    validation split read as the model's layers."""
    model = get_model(cfg.model)
    # every store read as the model's layers (refused in one line when one lacks them)
    train_data, val_data = (check_layers(model, d, cfg.model) for d in (train_data, val_data))
    extras = [(*e[:-1], check_layers(model, e[-1], cfg.model)) for e in extras]
    model.prepare()

    def stream_of(data: SplitData, rows: np.ndarray) -> ShardStream:
        return ShardStream(data, cfg.seed, cfg.buffer, augment=cfg.augment and cfg.augment_group,
                           ranks=(world.rank, world.size), images=reads_images(cfg.model), rows=rows)

    stream = stream_of(train_data, _subset(train_data, cfg.max_train_samples, cfg.seed, cfg.train_fraction))
    raw = [(train_data, stream.rows)]
    if extras:
        parts = [stream_of(d, d.rows) for *_, d in extras]
        stream = mixture.Mixture([stream, *parts], [1.0, *(w for _, _, _, w, _ in extras)],
                                 [len(train_data.index), *(len(d.index) for *_, d in extras)],
                                 ["run", *(spec for spec, *_ in extras)])
        raw += [(d, d.rows) for *_, d in extras]
    if train_data.source == "render":  # what the states arrive standardised with (and the agent frame's own)
        model.set_standardisation(stream.mean, stream.std, centre=stream.centre,
                                  raw_states=np.concatenate([raw_states_of(d, r) for d, r in raw]))
    return model.to(world.device), stream, val_data


def _start(run: Run, resume: bool, progress: bool) -> tuple[int, float, dict | None]:
    """(epochs done, best val ADE@6s, the generators' states or None): last.pt's on --resume, else a fresh
    start in a folder that holds no run."""
    last = run.dir / "last.pt"
    if (run.dir / PRETRAIN_MARKER).is_file():  # fit would mix its files into another kind of run
        raise CapsprepError(f"{run.dir} is a pretrain-map run dir: fit into another --run-dir (and start from this "
                            f"one with --init-from {run.dir} --init-parts encoder)")
    if resume:
        return _restore(last, run, progress)
    if last.is_file():
        raise CapsprepError(f"{run.dir} already holds a run: pass --resume to continue it or choose another --run-dir")
    return 0, float("inf"), None


def _init_source(cfg: TrainConfig) -> init_from.Source | None:
    if not cfg.init_from:
        if cfg.init_parts != "all" or cfg.keep_standardisation:
            raise CapsprepError("--init-parts and --keep-standardisation say what --init-from copies: pass --init-from")
        return None
    return init_from.open_source(cfg.init_from, cfg.init_parts, cfg.keep_standardisation)


def _write_record(run: Run) -> None:
    """config.json and splits.json (with the statistics the states were standardised with: the training
    store's, or with --keep-standardisation the source run's, written out, since no store of this run holds them;
    and with --also-train every other store trained on, with where its rows start among the run's row ids)."""
    if run.extras:
        offsets = run.train_stream.offsets
        run.split_record["also_train"] = [
            {"spec": spec, "out": str(out), "split": split, "weight": weight, "store_id": data.attrs["store_id"],
             "samples": int(len(data.rows)), "samples_per_epoch": mixture.samples_of(len(data.rows), weight, spec),
             "row_offset": int(offsets[k + 1])}
            for k, (spec, out, split, weight, data) in enumerate(run.extras)]
    if run.cfg.keep_standardisation:
        kept = run.init_record["trained_on"].get("stats") or {}
        run.split_record["stats"] = {**kept, "mean": run.train_stream.mean.tolist(),
                                     "std": run.train_stream.std.tolist(), "kept_from": run.init_record["path"]}
    else:
        run.split_record["stats"] = {k: run.train_data.attrs["stats"].get(k) for k in ("computed_on", "tracks_hash")}
    # the stores it trained on: eval and predict read them from here without being told --out again
    run.split_record["out"] = str(run.out) if location.is_remote(run.out) else str(Path(run.out).resolve())
    if run.writes:
        write_text(run.dir / "config.json", json.dumps({**run.cfg.to_dict(), "runtime": run.runtime_record()},
                                                       indent=2))
        write_text(run.dir / "splits.json", json.dumps(run.split_record, indent=2))


def _open_validation(run: Run, resume: bool) -> None:
    """The selection split's stream and targets, and the health probe: part of validation, at most 64 of the
    rows validated on (the first 64 by default). A resumed run keeps the health figures it has."""
    cfg, world = run.cfg, run.world
    rows = _subset(run.val_data, cfg.max_val_samples, cfg.seed)
    run.val_stream = ShardStream(run.val_data, cfg.seed, buffer=0, shuffle=False, ranks=(world.rank, world.size),
                                 rows=rows, images=reads_images(cfg.model))
    run.val_true = targets_of(run.val_data, rows)
    run.probe = tuple(t.to(world.device) for t in health_batch(run.val_data, 64, rows))
    path = run.dir / "health.json"
    run.health = read_json(path, "remove it to measure the health anew") if resume and path.is_file() else {}


def _initial_candidate(run: Run, progress: bool, what: str) -> float:
    """[ours] Where the run starts is the first candidate for best.pt: constant velocity (an untrained model on
    the cv prior with a zero decoder) or the weights of --init-from, so that a run whose epochs all validate
    worse (few samples) keeps it instead. Returns its ADE@6s."""
    ade, fde = run.validate(f"at the start ({what})")
    best = float(ade[-1])
    if run.writes:
        checkpoint.save(run.dir / "best.pt", run.checkpoint(0, best))
    if progress:
        print(f"epoch   0 ({what}) val ADE@{len(ade)}s {ade[-1]:.2f} FDE@{len(fde)}s "
              f"{fde[-1]:.2f}  *best", flush=True)
    return best


def _epoch(run: Run, epoch: int, best: float, step, progress: bool) -> tuple[dict, float, bool]:
    """Train one epoch, validate, watch the map path, write metrics and checkpoints: (its record, the best
    val ADE@6s so far, whether this epoch is the best)."""
    t0 = time.perf_counter()
    cfg, model = run.cfg, run.model
    run.check_stores(f"before epoch {epoch + 1}")
    rec = {"epoch": epoch + 1, "lr": run.opt.param_groups[0]["lr"]}
    try:
        rec.update(train_one_epoch(model, run.opt, run.train_stream, cfg, epoch, run.dir, progress, run.world, step,
                                   run.precision, run.scaler))
        run.sched.step()
        ade, fde = run.validate(f"after epoch {epoch + 1}")
    except Exception:
        # A store swapped in mid-read can hand a reader the new shard under the old metadata: it fails to
        # decode. Say the cause (the store changed), not the symptom (a "damaged" shard), when that is it.
        run.check_stores(f"during epoch {epoch + 1}")
        raise
    rec.update({"val_ade": ade.tolist(), "val_fde": fde.tolist(), "seconds": time.perf_counter() - t0})
    if run.world.on:
        rec["world_size"] = run.world.size
    if epoch == 0:
        run.health["epoch_1"] = rec["health"] = _health(model, run.probe, cfg, "after epoch 1", progress)
        run.save_health()
        _refuse_dead(rec["health"], cfg, run.dir / "health.json")
    elif model.reads_layers:  # the map path, watched every epoch (one batch)
        h = _health(model, run.probe, cfg, "", progress=False)
        rec["health"] = {k: h[k] for k in ("z_norm", "z_spread", "map_effect_m")}
    run.check_stores(f"during epoch {epoch + 1}")  # before anything of the epoch is written
    improved = ade[-1] < best
    best = min(best, float(ade[-1]))
    if improved:
        run.best_epoch = epoch + 1
    ck = run.checkpoint(epoch + 1, best)
    # Metrics, then best, then last: a kill between any two leaves last.pt one epoch behind,
    # and the resumed run redoes that epoch (deterministically) and rewrites the others.
    if run.writes:
        append_text(run.dir / "metrics.jsonl", json.dumps(rec) + "\n")
        if improved:
            checkpoint.save(run.dir / "best.pt", ck)
        checkpoint.save(run.dir / "last.pt", ck)
    if run.after_epoch is not None:
        run.after_epoch()
    return rec, best, improved


def _seed(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)


def _restore(last: Path, run: Run, progress: bool) -> tuple[int, float, dict]:
    """--resume: model, optimiser and schedule from last.pt; (epochs done, best val ADE@6s, the generators'
    states, to be set just before the next epoch: anything drawn in between would shift map dropout's draws)."""
    if not last.is_file():
        raise CapsprepError(f"--resume: no checkpoint {last}")
    ck = checkpoint.resume_from(last)
    if config_from_dict(ck["config"]).recipe() != run.cfg.recipe():  # fields added since: their defaults
        raise CapsprepError(f"--resume: {last} was trained with another config (profile "
                            f"{ck['config'].get('profile')}); use a new --run-dir or the same options")
    check_trained_stores(ck.get("store_ids", {}), run.store_ids(), last, run.allow_changed_stores)
    run.model.load_state_dict(ck["model"])
    run.init_record = ck.get("init_from")
    run.opt.load_state_dict(ck["optimizer"])
    run.sched.load_state_dict(ck["scheduler"])
    if ck.get("scaler") and run.scaler.is_enabled():
        run.scaler.load_state_dict(ck["scaler"])
    if progress and ck.get("world_size", 1) != run.world.size:
        print(f"resuming a run of {ck.get('world_size', 1)} process(es) on {run.world.size}: the same global batch, "
              f"the shards dealt anew", flush=True)
    run.best_epoch = int(ck.get("best_epoch", ck["epoch"]))  # a checkpoint of before --patience: now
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
            f"samples/s) val ADE@{len(rec['val_ade'])}s {rec['val_ade'][-1]:.2f} FDE@{len(rec['val_fde'])}s "
            f"{rec['val_fde'][-1]:.2f}"
            + (f" | z spread {h['z_spread']:.3g}, map moves it {h['map_effect_m']:.3g} m" if "z_spread" in h else "")
            + ("  *best" if improved else ""))


