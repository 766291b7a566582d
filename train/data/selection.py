"""Which rows train, validate and test a run: named splits, or scenes held out of the training split.

Defaults follow the version the outputs were made from (OUT/dataset.json): train / train_val / val
for trainval, mini_train / holdout / mini_val for mini, which has no validation split. The hold-out
takes whole scenes (samples of one scene are strongly correlated), chosen by the run's seed, and the
checkpoint is never selected on the split that is reported.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.splits import HOLDOUT, TRAINVAL, splits_of
from capsprep.pipeline.store import advice, layout, location, readers
from capsprep.train.data.stream import SplitData, load_split, with_layers


def dataset_splits(out):
    """The version's split roles for the outputs in OUT (trainval's when OUT predates the marker)."""
    path = layout.dataset_marker(out)
    if not location.is_file(path):
        return TRAINVAL
    return splits_of(json.loads(location.read_text(path))["version"])


def holdout_scenes(scenes: np.ndarray, frac: float, seed: int) -> list[str]:
    """Whole scenes held out of the training split: round(frac * scenes), at least 1, never all."""
    names = sorted(set(scenes.tolist()))
    n_hold = max(1, int(round(frac * len(names))))
    if len(names) - n_hold < 1:
        raise CapsprepError(f"a hold-out of {n_hold} of {len(names)} scene(s) would leave no training scene: "
                            "use a training split with more scenes or pass --val-split")
    pick = np.random.default_rng([seed, 7]).permutation(len(names))[:n_hold]
    return sorted(names[i] for i in pick)


def stats_id(data: SplitData) -> tuple:
    s = data.attrs.get("stats") or {}
    return s.get("computed_on"), s.get("tracks_hash"), tuple(s.get("mean", ())), tuple(s.get("std", ()))


def check_same_stats(a: SplitData, b: SplitData, what: str) -> None:
    if stats_id(a) != stats_id(b):
        sa, sb = stats_id(a)[0], stats_id(b)[0]
        raise CapsprepError(
            f"{a.attrs['split']} is standardised with the statistics of {sa}, {what} {b.attrs['split']} with "
            f"those of {sb or 'another run'}: rerun "
            f"`{advice.capsprep('states', split=b.attrs['split'], stats_split=sa, out=b.out, overwrite=True)}` and "
            f"`{advice.capsprep('render', split=b.attrs['split'], out=b.out, overwrite=True)}`")


def store_dims(data: SplitData) -> dict:
    """The store's observed and future steps ({"T": .., "F": ..}; the raster store has its F only)."""
    dims = dict(data.attrs.get("dims") or {})
    if "F" not in dims and data.attrs.get("future_steps"):
        dims["F"] = int(data.attrs["future_steps"])
    return dims


def check_same_dims(a: SplitData, b: SplitData, what: str) -> None:
    """One line when two splits' windows differ (tracks run with other --history-s / --future-s)."""
    da, db = store_dims(a), store_dims(b)
    if da and db and da != db:
        raise CapsprepError(f"{a.attrs['split']} has {da} observed / future steps, {what} {b.attrs['split']} "
                            f"{db}: rerun "
                            f"`{advice.capsprep('tracks', split=b.attrs['split'], out=b.out, overwrite=True)}` with "
                            f"{a.attrs['split']}'s --history-s and --future-s, then its states and render with "
                            f"--overwrite")


def resolve(out, cfg, source: str = "render"):
    """(cfg with concrete split names, train data, val data, record for config.json); `source`: the store the
    model reads (the registry's `store_of`)."""
    roles = dataset_splits(out)
    train_split = cfg.train_split or roles.train
    val_split = cfg.val_split or (roles.val if train_split == roles.train else HOLDOUT)
    if val_split == train_split:
        raise CapsprepError(f"--val-split {val_split} is the training split: pass another split or 'holdout'")
    cfg = dataclasses.replace(cfg, train_split=train_split, val_split=val_split)
    train = load_split(out, train_split, cfg.include_flagged, source)
    if source == "render":  # a map encoder's input channels: --layers of the training store's, by name, or all
        names = tuple(cfg.layers) or tuple(train.attrs["layer_names"])
        train = with_layers(train, names)
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, layer_names=names))
    future = store_dims(train).get("F")
    if future is not None:  # the model predicts the future the store holds (tracks --future-s), not 6 s
        if int(future / cfg.model.hz) < 1:
            raise CapsprepError(f"{train_split}'s future is {future} points ({future / cfg.model.hz:g} s): a "
                                f"prediction needs at least one whole second to be scored (capsprep tracks "
                                f"--future-s 1 or more)")
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, future_steps=int(future)))
    record = {"train": train_split, "val": val_split}
    if val_split == HOLDOUT:
        scenes = train.index.scene_name.to_numpy()
        held = holdout_scenes(scenes[train.rows], cfg.holdout_frac, cfg.seed)
        in_held = np.isin(scenes[train.rows], held)
        val = dataclasses.replace(train, rows=train.rows[in_held])
        train = dataclasses.replace(train, rows=train.rows[~in_held])
        record["holdout_scenes"] = held
        record["train_scenes"] = sorted(set(scenes[train.rows].tolist()))
    else:
        val = load_split(out, val_split, cfg.include_flagged, source)  # read as the model's layers: fit's check
        check_same_stats(train, val, "the validation split")
        check_same_dims(train, val, "the validation split")
    if cfg.train_maps:
        train, val = (on_maps(d, cfg.train_maps) for d in (train, val))
        record["train_maps"] = list(cfg.train_maps)
    return cfg, train, val, record


def on_maps(data: SplitData, maps) -> SplitData:
    """The split's used rows on the scenes of `maps` only."""
    names = data.index.map_name.to_numpy()
    keep = data.rows[np.isin(names[data.rows], list(maps))]
    if len(keep) == 0:
        have = ", ".join(sorted(set(names[data.rows].tolist())))
        raise CapsprepError(f"{data.attrs['split']} has no samples on {', '.join(maps)} (its maps: {have})")
    return dataclasses.replace(data, rows=keep)


def check_report_split(split: str, record: dict) -> None:
    """Refuse to report on the split the checkpoint was selected on, or trained on."""
    if split == record.get("val"):
        raise CapsprepError(f"the checkpoint was selected on {split}: report on another split "
                            "(the version's test split by default)")
    if split == record.get("train"):
        raise CapsprepError(f"the model was trained on {split}: report on another split")


def run_record(run_dir) -> dict:
    path = Path(run_dir) / "splits.json"
    if not path.is_file():
        return {"train": "train", "val": "train_val"}
    return readers.read_json(path, "retrain the run with `capstrain fit` (its splits.json says what it read)")
