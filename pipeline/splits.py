"""Which prediction-challenge splits a nuScenes version has, and which one trains, validates and tests.

The rule is the devkit's own (`nuscenes.utils.splits.create_splits_logs`): `train` / `val` belong to
versions ending in "trainval", `mini_train` / `mini_val` to versions ending in "mini". The challenge
adds `train_val` (200 scenes held out of train) to trainval. The mini scenes are also trainval
scenes, so a trainval dataroot may process the mini splits too; a mini dataroot has nothing else.
"""

from __future__ import annotations

from dataclasses import dataclass

from capsprep.pipeline.errors import CapsprepError

HOLDOUT = "holdout"  # [ours] validation on whole scenes held out of the training split


@dataclass(frozen=True)
class VersionSplits:
    train: str  # fits the model and the standardisation statistics
    val: str  # selects the checkpoint ("holdout" where the version has no validation split)
    test: str  # is reported
    own: tuple[str, ...]  # what `make preprocess` processes
    allowed: tuple[str, ...]  # what any stage accepts


TRAINVAL = VersionSplits("train", "train_val", "val", ("train", "train_val", "val"),
                         ("train", "train_val", "val", "mini_train", "mini_val"))
MINI = VersionSplits("mini_train", HOLDOUT, "mini_val", ("mini_train", "mini_val"), ("mini_train", "mini_val"))


ALL_SPLITS = TRAINVAL.allowed  # every split a stage accepts under some version (mini's are trainval's too)


def splits_of(version: str) -> VersionSplits:
    """The splits of nuScenes `version` (e.g. v1.0-trainval, v1.0-mini); an unknown kind is an error."""
    if version.endswith("trainval"):
        return TRAINVAL
    if version.endswith("mini"):
        return MINI
    raise CapsprepError(f"version {version!r} has no prediction-challenge splits (v1.0-test has no futures); "
                        "use a version ending in 'trainval' or 'mini'")


def check_split(version: str, split: str) -> None:
    """One clear line when `split` is not one of the version's splits."""
    vs = splits_of(version)
    if split not in vs.allowed:
        raise CapsprepError(f"{version} has no split {split!r}: its splits are {', '.join(vs.allowed)}")


def check_split_name(split: str) -> None:
    """One clear line when no version has a split of that name (a reader called from Python, whose split is not a
    command-line choice)."""
    if split not in ALL_SPLITS:
        raise CapsprepError(f"{split!r} is not a prediction-challenge split (one of: {', '.join(ALL_SPLITS)})")
