"""Real nuScenes as people have it: v1.0-mini end to end, statistics of a named split, any split to
train on, a scene hold-out where the version has no validation split, outputs that never collide."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr

from capsprep.pipeline.config import TracksConfig
from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.splits import splits_of
from capsprep.pipeline.stages.tracks import run_tracks
from capsprep.pipeline.store import parquet
from capsprep.train.config import PROFILES, ModelConfig
from capsprep.train.data.selection import holdout_scenes
from capsprep.train.engine.fit import fit

TINY = dataclasses.replace(PROFILES["quick"], epochs=1, batch_size=16, max_train_samples=48, max_val_samples=16,
                           model=ModelConfig(maps_of="last"))


def test_a_mini_dataroot_holds_only_the_mini_scenes_and_splits(mini_root):
    from nuscenes import NuScenes
    from nuscenes.eval.prediction.splits import get_prediction_challenge_split
    from nuscenes.utils.splits import mini_train, mini_val

    nusc = NuScenes("v1.0-mini", str(mini_root), verbose=False)
    assert {s["name"] for s in nusc.scene} == set(mini_train) | set(mini_val)
    pred = json.loads((mini_root / "maps/prediction/prediction_scenes.json").read_text())
    assert set(pred) <= set(mini_train) | set(mini_val)
    assert get_prediction_challenge_split("mini_train", str(mini_root))
    assert get_prediction_challenge_split("mini_val", str(mini_root))


def test_the_version_decides_the_split_roles():
    assert (splits_of("v1.0-trainval").train, splits_of("v1.0-trainval").val) == ("train", "train_val")
    assert (splits_of("v1.0-mini").train, splits_of("v1.0-mini").val, splits_of("v1.0-mini").test) == \
        ("mini_train", "holdout", "mini_val")
    with pytest.raises(CapsprepError, match="no prediction-challenge splits"):
        splits_of("v1.0-test")


def test_a_split_the_version_lacks_is_one_line_listing_the_ones_it_has(mini_root, tmp_path):
    with pytest.raises(CapsprepError, match="v1.0-mini has no split 'val': its splits are mini_train, mini_val"):
        run_tracks(mini_root, "v1.0-mini", tmp_path, "val", TracksConfig())
    assert not (tmp_path / "tracks").exists()


def test_mini_statistics_default_to_mini_train_and_every_store_says_so(mini_stores):
    stats = json.loads((mini_stores / "states" / "stats-mini_train.json").read_text())
    assert stats["computed_on"] == "mini_train" and stats["tracks_file"] == "tracks/mini_train.parquet"
    for split in ("mini_train", "mini_val"):
        assert zarr.open_group(mini_stores / "render" / f"{split}.zarr", mode="r").attrs["stats"] == stats


def test_outputs_of_another_dataroot_are_refused_and_left_as_they_were(mini_root, synth_root, tmp_path):
    out = tmp_path / "out"
    run_tracks(mini_root, "v1.0-mini", out, "mini_val", TracksConfig())
    before = (out / "tracks" / "mini_val.parquet").read_bytes()
    with pytest.raises(CapsprepError, match="holds outputs of .* pass --out data/processed-"):
        run_tracks(synth_root, "v1.0-trainval", out, "mini_val", TracksConfig(), overwrite=True)
    assert (out / "tracks" / "mini_val.parquet").read_bytes() == before


def test_an_outputs_dataset_is_its_tables_content_recorded_with_the_first_output(tiny_root, tmp_path):
    """A copy or a move of a dataroot is the same dataset; a run that fails before its first output claims
    nothing, so the dataroot, once fixed, is still welcome."""
    root, out = tmp_path / "root", tmp_path / "out"
    shutil.copytree(tiny_root, root)
    table = root / "v1.0-trainval" / "sample_annotation.json"
    good = table.read_bytes()
    table.write_text("[{")  # damaged: the devkit cannot load it
    with pytest.raises(CapsprepError):
        run_tracks(root, "v1.0-trainval", out, "val", TracksConfig())
    assert not (out / "dataset.json").exists()
    table.write_bytes(good)
    run_tracks(root, "v1.0-trainval", out, "val", TracksConfig())
    record = json.loads((out / "dataset.json").read_text())
    assert record["dataroot"] == str(root.resolve()) and len(record["tables_sha"]) == 16
    moved = tmp_path / "moved"
    root.rename(moved)
    run_tracks(moved, "v1.0-trainval", out, "val", TracksConfig(), overwrite=True)  # the same tables: accepted
    run_tracks(tiny_root, "v1.0-trainval", out, "train", TracksConfig())  # the original, byte for byte: too
    moved.rename(root)  # back where the record says, and a table edited there: the outputs are of the old tables
    log = root / "v1.0-trainval" / "log.json"
    log.write_text(log.read_text().replace('"logfile"', '"logfile" ', 1))
    with pytest.raises(CapsprepError, match="as they were before it was written again.*make clean"):
        run_tracks(root, "v1.0-trainval", out, "val", TracksConfig(), overwrite=True)


def test_a_refused_stage_leaves_every_file_of_out_as_it_was(mini_root, synth_root, tmp_path):
    """The lock file is written only after the checks that refuse (issue 25: it was rewritten first)."""
    from tests import cli

    out = tmp_path / "out"
    assert cli.capsprep("tracks", "--split", "mini_val", "--dataroot", mini_root, "--version", "v1.0-mini",
                        "--out", out).returncode == 0
    before = {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in out.rglob("*") if p.is_file()}
    for args in (("--dataroot", synth_root, "--version", "v1.0-trainval", "--split", "train"),  # another dataset
                 ("--dataroot", mini_root, "--version", "v1.0-mini", "--split", "val"),  # a split mini lacks
                 ("--dataroot", tmp_path / "nowhere", "--version", "v1.0-mini", "--split", "mini_val")):
        r = cli.capsprep("tracks", *args, "--out", out)
        assert r.returncode != 0 and len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in out.rglob("*") if p.is_file()} == before
    fresh = tmp_path / "fresh"
    assert cli.capsprep("tracks", "--split", "val", "--dataroot", mini_root, "--version", "v1.0-mini",
                        "--out", fresh).returncode != 0
    assert not fresh.exists()


def test_holdout_takes_whole_scenes_deterministically_and_never_all():
    scenes = np.array(["a", "a", "b", "c", "c", "d", "e"])
    held = holdout_scenes(scenes, 0.2, seed=0)
    assert held == holdout_scenes(scenes, 0.2, seed=0) and len(held) == 1
    assert holdout_scenes(scenes, 0.2, seed=1) != held or len(set(scenes)) == 1
    with pytest.raises(CapsprepError, match="would leave no training scene"):
        holdout_scenes(np.array(["only", "only"]), 0.2, seed=0)


@pytest.mark.slow  # 5 s: a fit on mini
def test_mini_trains_on_mini_train_selects_on_held_out_scenes_and_reports_on_mini_val(mini_stores, tmp_path):
    from capsprep.train.eval.report import evaluate

    res = fit(mini_stores, tmp_path / "r", TINY, progress=False)
    assert res["history"]
    rec = json.loads((tmp_path / "r" / "splits.json").read_text())
    cfg = json.loads((tmp_path / "r" / "config.json").read_text())
    assert (rec["train"], rec["val"]) == ("mini_train", "holdout")
    assert (cfg["train_split"], cfg["val_split"]) == ("mini_train", "holdout")
    index = parquet.read_table(mini_stores / "render" / "mini_val.index.parquet", "render_index", "")[0].to_pandas()
    assert rec["holdout_scenes"] and not set(rec["holdout_scenes"]) & set(rec["train_scenes"])
    assert not set(rec["holdout_scenes"]) & set(index.scene_name)
    results = evaluate(mini_stores, tmp_path / "r")["results"]
    assert results["capsule"]["split"] == "mini_val" and results["capsule"]["n"] == int(index.map_ok.sum())
    with pytest.raises(CapsprepError, match="trained on mini_train"):
        evaluate(mini_stores, tmp_path / "r", split="mini_train")


def test_validating_on_the_training_split_or_reporting_on_the_selection_split_is_refused(stores, tmp_path):
    from capsprep.train.eval.report import evaluate

    with pytest.raises(CapsprepError, match="is the training split"):
        fit(stores, tmp_path / "a", dataclasses.replace(TINY, val_split="train"), progress=False)
    fit(stores, tmp_path / "b", dataclasses.replace(TINY, val_split="val"), progress=False)
    with pytest.raises(CapsprepError, match="selected on val"):
        evaluate(stores, tmp_path / "b", split="val")


def test_train_and_validation_standardised_differently_are_refused(stores, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(stores / "render", out / "render")
    grp = zarr.open_group(out / "render" / "train_val.zarr", mode="r+")
    grp.attrs["stats"] = {**grp.attrs["stats"], "computed_on": "val", "mean": [0.0] * 5}
    with pytest.raises(CapsprepError, match="statistics of train, the validation split train_val with those of val"):
        fit(out, tmp_path / "r", TINY, progress=False)


@pytest.mark.slow
def test_make_demo_runs_end_to_end_on_a_mini_dataroot(mini_root, tmp_path):
    repo = Path(__file__).resolve().parents[1]
    out, run = tmp_path / "out", tmp_path / "run"
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAPSPREP_")}
    cmd = ["make", "--no-print-directory", "demo", f"DATAROOT={mini_root}", "VERSION=v1.0-mini", f"OUT={out}",
           f"RUN={run}", "FIT_ARGS=--epochs 1", f"PY={sys.executable}"]
    proc = subprocess.run(cmd, cwd=repo, env=env, capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    results = json.loads((run / "results.json").read_text())
    assert set(results) == {"capsule", "states", "const_vel_heading", "physics_oracle"}
    assert {r["split"] for r in results.values()} == {"mini_val"}
    rec = json.loads((run / "splits.json").read_text())
    assert rec["val"] == "holdout" and not set(rec["holdout_scenes"]) & set(rec["train_scenes"])
    assert not (out / "render" / "train.zarr").exists()  # only the version's own splits
    assert json.loads((out / "dataset.json").read_text())["version"] == "v1.0-mini"
