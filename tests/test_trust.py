"""Trust: the tool destroys nothing it did not make, runs no code from a file, trains on no store that
changed under it, and passes no absurd value on silently (docs/threat-model.md). Each test is a case a
careful user or a reviewer reproduced: what they did, and what they must see."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from capsprep.pipeline.config import PAPER_WINDOW, RenderConfig

from . import cli
from .test_faults import capsprep_here, digest, one_line

REPO = Path(__file__).resolve().parents[1]


# --- 1. never destroy what is not ours ---------------------------------------------------------------

def _own_nuscenes(root: Path) -> Path:
    (root / "v1.0-trainval").mkdir(parents=True)
    (root / "v1.0-trainval" / "sample.json").write_text("[]")
    (root / "notes.txt").write_text("mine")
    return root


def test_synth_overwrite_refuses_a_folder_that_is_not_an_embedded_dataroot(tmp_path):
    theirs = _own_nuscenes(tmp_path / "nuscenes")
    before = digest(theirs)
    r = cli.capsprep("synth", theirs, "--overwrite", "--scenes", "3")
    assert r.returncode == 2 and "no embedded dataroot" in one_line(r)
    assert digest(theirs) == before


def test_synth_never_writes_where_capsprep_dataroot_points():
    # CAPSPREP_DATAROOT names the user's own nuScenes for the readers; synth's default is the embedded path.
    code = ("from capsprep.pipeline.cli import synth; from pipeline.config import EMBEDDED_DATAROOT, DEFAULT_DATAROOT; "
            "print(synth.params[0].default == EMBEDDED_DATAROOT, str(DEFAULT_DATAROOT))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       env={**os.environ, "CAPSPREP_DATAROOT": "/their/nuscenes"})
    assert r.stdout.split() == ["True", "/their/nuscenes"], r.stderr


def test_synth_overwrite_replaces_an_embedded_dataroot(tiny_root, tmp_path):
    mine = tmp_path / "synth"
    shutil.copytree(tiny_root, mine)
    (mine / "stale.txt").write_text("from an older synth")
    r = cli.capsprep("synth", mine, "--overwrite", "--scenes", "3")
    assert r.returncode == 0, r.stderr
    assert (mine / "SYNTH.json").is_file() and not (mine / "stale.txt").exists()


def _make(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(["make", "--no-print-directory", "-f", str(REPO / "Makefile"), *args], cwd=REPO,
                          capture_output=True, text=True, env={**os.environ, **(env or {})})


@pytest.mark.parametrize("var", ["OUT", "PAPER_OUT", "RUN", "DATAROOT", "VERSION", "IS_EMBEDDED"])
def test_make_clean_never_takes_what_it_deletes_from_the_environment(var, tmp_path):
    victim = str(tmp_path / "home")
    r = _make("-n", "clean", env={var: victim})
    assert r.returncode == 0, r.stderr
    assert victim not in r.stdout and "data/processed" in r.stdout


def test_make_clean_leaves_a_folder_without_our_marker_alone(tmp_path):
    theirs = _own_nuscenes(tmp_path / "theirs")
    before = digest(theirs)
    r = subprocess.run(["make", "--no-print-directory", "-f", str(REPO / "Makefile"), "clean", f"OUT={theirs}",
                        f"DATAROOT={theirs}"], cwd=tmp_path, capture_output=True, text=True)
    assert r.returncode == 0 and "left alone" in r.stderr
    assert digest(theirs) == before


def test_make_clean_removes_an_output_folder_of_ours_and_the_tables_one_beside_it(tmp_path):
    ours, paper = tmp_path / "processed", tmp_path / "processed-paper"
    for d in (ours, paper):
        (d / "tracks").mkdir(parents=True)
        (d / "dataset.json").write_text("{}")
    r = subprocess.run(["make", "--no-print-directory", "-f", str(REPO / "Makefile"), "clean", f"OUT={ours}",
                        f"DATAROOT={tmp_path / 'elsewhere'}"], cwd=tmp_path, capture_output=True, text=True)
    assert r.returncode == 0 and not ours.exists() and not paper.exists(), r.stderr


def test_make_tables_renders_the_papers_window_into_a_store_of_its_own():
    # Table I is the paper's setup: its store is PAPER_WINDOW's, not the default 40 m one that demo trains on
    r = _make("-n", "tables")
    assert r.returncode == 0, r.stderr
    w = RenderConfig(**PAPER_WINDOW)
    line = next(x for x in r.stdout.splitlines() if "capsprep preprocess" in x)
    assert f"--extent-m {w.extent_m:g} --px-per-m {w.px_per_m:g}" in line
    assert (w.extent_m, w.px_per_m) != (RenderConfig().extent_m, RenderConfig().px_per_m)
    r = _make("-n", "-p", "tables")
    assert re.search(r"^tables: (export )?CAPSPREP_OUT := .*data/processed-paper$", r.stdout, re.M), "its own OUT"


def test_make_clean_of_the_embedded_data_removes_make_trains_runs_only_where_fit_made_them(tmp_path):
    # a new embedded dataroot would refuse to resume runs trained on the old one: clean takes them with it
    ours, theirs = tmp_path / "runs" / "quick", tmp_path / "runs" / "quick-states"
    ours.mkdir(parents=True)
    (ours / "config.json").write_text("{}")
    theirs.mkdir()
    (theirs / "notes.txt").write_text("mine")
    r = subprocess.run(["make", "--no-print-directory", "-f", str(REPO / "Makefile"), "clean"], cwd=tmp_path,
                       capture_output=True, text=True)  # here, data/nuscenes-synth is the embedded dataroot
    assert r.returncode == 0 and not ours.exists(), r.stderr
    assert (theirs / "notes.txt").read_text() == "mine" and "left alone" in r.stderr


def test_a_symlinked_lock_is_refused_and_its_target_untouched(tiny_root, tmp_path):
    out, victim = tmp_path / "out", tmp_path / "victim"
    victim.write_text("precious")
    (out / ".locks").mkdir(parents=True)
    (out / ".locks" / "tracks-val.lock").symlink_to(victim)
    r = capsprep_here("tracks", "--split", "val", root=tiny_root, out=out)
    assert r.returncode == 2 and "symbolic link" in one_line(r)
    assert victim.read_text() == "precious" and not (out / "tracks").exists()


def test_a_symlink_at_an_old_temporary_name_is_never_written_through(tmp_path):
    from capsprep.pipeline.store.atomic import write_text

    victim = tmp_path / "victim"
    victim.write_text("precious")
    for name in (f".a.json.tmp-{os.getpid()}", ".a.json.tmp-0"):  # the predictable names of before
        (tmp_path / name).symlink_to(victim)
    write_text(tmp_path / "a.json", "new")
    assert victim.read_text() == "precious" and (tmp_path / "a.json").read_text() == "new"


def test_a_file_written_new_refuses_a_link_or_a_file_already_at_its_name(tmp_path):
    from capsprep.pipeline.store.atomic import write_new

    victim = tmp_path / "victim"
    victim.write_text("precious")
    (tmp_path / "zarr.json").symlink_to(victim)
    with pytest.raises(OSError):
        write_new(tmp_path / "zarr.json", b"planted")
    with pytest.raises(FileExistsError):
        write_new(victim, b"over")
    assert victim.read_text() == "precious"
    write_new(tmp_path / "fresh.json", b"{}")
    assert (tmp_path / "fresh.json").read_bytes() == b"{}"


def test_a_kill_between_the_two_renames_of_swap_in_is_repaired_by_the_rerun(tiny_root, tiny_out, tmp_path):
    from capsprep.pipeline.store import layout
    from capsprep.pipeline.store.readers import open_store

    out = tmp_path / "out"
    shutil.copytree(tiny_out, out)
    index, pending = layout.store_index(out, "render", "val"), layout.store_index_pending(out, "render", "val")
    old_index = index.read_bytes()
    assert capsprep_here("render", "--split", "val", "--overwrite", root=tiny_root, out=out).returncode == 0
    # the state a kill after `os.replace(partial, final)` leaves: the new store, the old index, the new pending
    os.replace(index, pending)
    index.write_bytes(old_index)
    with pytest.raises(Exception, match="pairs them again"):
        open_store(out, "val")
    r = capsprep_here("render", "--split", "val", root=tiny_root, out=out)
    assert r.returncode == 0 and "up to date" in r.stdout, r.stderr
    grp, idx = open_store(out, "val")
    assert len(idx) == grp.attrs["n"] and not pending.exists()
    # without the pending index (it was lost too), the rerun builds the pair again
    index.write_bytes(old_index)
    r = capsprep_here("render", "--split", "val", root=tiny_root, out=out)
    assert r.returncode == 0 and "samples" in r.stdout, r.stdout
    open_store(out, "val")


def test_a_store_made_with_other_options_is_refused_naming_each_option_and_left_as_it_is(tiny_root, tiny_out):
    store = tiny_out / "render" / "val.zarr"
    before = {p: p.read_bytes() for p in store.rglob("*") if p.is_file()}
    r = capsprep_here("render", "--split", "val", "--extent-m", "12", "--line-width-m", "2", root=tiny_root,
                      out=tiny_out)
    assert r.returncode != 0 and len(r.stderr.strip().splitlines()) == 1
    assert f"--extent-m {RenderConfig().extent_m} in the store, 12.0 now" in r.stderr and "--line-width-m" in r.stderr
    assert "--overwrite" in r.stderr and "--layers" not in r.stderr  # only what differs
    assert {p: p.read_bytes() for p in store.rglob("*") if p.is_file()} == before


def test_what_out_records_is_not_asked_for_again_and_help_lists_only_what_a_command_uses(tiny_out, monkeypatch):
    monkeypatch.delenv("CAPSPREP_DATAROOT", raising=False)
    monkeypatch.delenv("CAPSPREP_VERSION", raising=False)
    r = cli.capsprep("baselines", "--split", "val", "--overwrite", "--out", tiny_out)  # the dataroot from dataset.json
    assert r.returncode == 0, r.stderr
    for command in ("verify", "show"):
        text = cli.capsprep(command, "--help").stdout
        assert "--out" in text and "--dataroot" not in text and "--version" not in text, command


def test_a_commands_version_option_missing_its_value_says_which_version_it_is():
    r = cli.capsprep("tracks", "--split", "val", "--version")
    assert r.returncode == 2 and "nuScenes version folder" in r.stderr and "`capsprep --version`" in r.stderr


# --- 2. never run code from a file ---------------------------------------------------------------------

class _Plant:
    """What a crafted file unpickles into with a permissive loader: a call that leaves a mark on disk."""

    def __init__(self, mark: Path):
        self.mark = mark

    def __reduce__(self):
        return (Path.write_text, (self.mark, "ran"))


def _crafted_checkpoint(path: Path, mark: Path) -> None:
    """A checkpoint with a valid SHA-256 header (anyone can write one) and code inside."""
    import hashlib
    import io

    import torch

    from capsprep.train.engine.checkpoint import MAGIC

    buf = io.BytesIO()
    torch.save({"model": {}, "config": {}, "epoch": 1, "payload": _Plant(mark)}, buf)
    payload = buf.getvalue()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(MAGIC + hashlib.sha256(payload).hexdigest().encode() + b"\n" + payload)


def test_a_crafted_checkpoint_is_refused_in_one_line_and_runs_nothing(tmp_path):
    run, mark = tmp_path / "run", tmp_path / "pwned"
    _crafted_checkpoint(run / "best.pt", mark)
    r = cli.capstrain("summary", "--run-dir", run)
    assert r.returncode == 2 and "refused" in one_line(r) and "never unpickled" in r.stderr
    assert not mark.exists()


def test_an_old_checkpoint_with_numpy_inside_is_refused_in_one_line(tmp_path):
    import io

    import numpy as np
    import torch

    path = tmp_path / "run" / "last.pt"
    path.parent.mkdir()
    buf = io.BytesIO()
    torch.save({"model": {}, "rng": {"numpy": np.random.get_state()}}, buf)  # as fit saved it before
    path.write_bytes(buf.getvalue())
    r = cli.capstrain("summary", "--run-dir", tmp_path / "run")
    assert r.returncode == 2, r.stderr
    from capsprep.train.engine import checkpoint

    with pytest.raises(checkpoint.UnsafeCheckpoint, match="numpy"):
        checkpoint.load(path)


def test_a_checkpoint_holds_its_config_as_json_and_loads_weights_only(tmp_path):
    import io
    import zipfile

    import torch

    from capsprep.train.engine import checkpoint

    path = tmp_path / "ck.pt"
    checkpoint.save(path, {"model": {"w": torch.ones(2)}, "config": {"profile": "quick", "seed": 3}})
    raw = path.read_bytes().split(b"\n", 1)[1]
    with zipfile.ZipFile(io.BytesIO(raw)) as z:  # torch.save's zip: the pickle names no class of ours
        pickled = next(z.read(n) for n in z.namelist() if n.endswith("data.pkl"))
    assert b"capsprep.train.config" not in pickled and b'"profile": "quick"' in pickled
    assert checkpoint.load(path)["config"] == {"profile": "quick", "seed": 3}


def test_a_crafted_trajectory_set_is_refused_and_runs_nothing(tmp_path):
    import pickle

    from capsprep.pipeline.errors import CapsprepError
    from capsprep.pipeline.store.readers import load_set

    path, mark = tmp_path / "epsilon_2.pkl", tmp_path / "pwned"
    path.write_bytes(pickle.dumps([[[0.0, 1.0]] * 12, _Plant(mark)]))
    with pytest.raises(CapsprepError, match="refused"):
        load_set(path)
    assert not mark.exists()
    r = cli.capstrain("fit", "--model", "covernet", "--trajectory-set", path, "--run-dir", tmp_path / "run")
    assert r.returncode == 2 and "refused" in one_line(r) and not mark.exists()


def test_the_published_trajectory_set_format_still_loads(tmp_path):
    import pickle

    from capsprep.pipeline.store.readers import load_set

    path = tmp_path / "epsilon_8.pkl"  # the devkit's published sets: lists of [12, 2] lists of floats
    path.write_bytes(pickle.dumps([[[float(k), 0.5 * t] for t in range(12)] for k in range(3)]))
    assert load_set(path).shape == (3, 12, 2)


# --- 3. never train on a store that changed ------------------------------------------------------------

def _train_copy(stores: Path, dst: Path) -> Path:
    """train, train_val and val of the shared stores, copied: a test that renders again works on its own."""
    shutil.copytree(stores, dst, ignore=shutil.ignore_patterns(".locks", "map_cache", "cache", "raster"))
    return dst


def test_a_store_rendered_again_during_an_epoch_stops_the_run_and_saves_nothing_of_it(stores, synth_root, tmp_path,
                                                                                    monkeypatch):
    import dataclasses

    from capsprep.pipeline.errors import CapsprepError
    from capsprep.train.config import PROFILES
    from capsprep.train.engine import fit as fit_module

    out, run = _train_copy(stores, tmp_path / "out"), tmp_path / "run"
    real = fit_module.train_one_epoch

    def epoch_while_another_job_renders(*args, **kwargs):  # the render runs for real, inside epoch 2
        rec = real(*args, **kwargs)
        if args[4] == 1:
            r = cli.capsprep("render", "--split", "train_val", "--overwrite", "--rotate", "--dataroot", synth_root,
                             "--out", out)
            assert r.returncode == 0, r.stderr
        return rec

    monkeypatch.setattr(fit_module, "train_one_epoch", epoch_while_another_job_renders)
    cfg = dataclasses.replace(PROFILES["quick"], epochs=3, batch_size=8, max_train_samples=16, max_val_samples=8,
                              model=dataclasses.replace(PROFILES["quick"].model, name="states"))
    with pytest.raises(CapsprepError, match="changed under this run during epoch 2"):
        fit_module.fit(out, run, cfg, progress=False)
    assert fit_module.checkpoint.load(run / "last.pt")["epoch"] == 1  # epoch 2 was not saved


def test_a_read_that_fails_because_the_store_was_rendered_again_says_that_it_changed(stores, synth_root, tmp_path,
                                                                                      monkeypatch):
    """A render swapped in mid-read can give a reader the new shard under the old metadata: the read fails to
    decode. The run names the cause, not a "damaged" shard."""
    import dataclasses

    from capsprep.pipeline.errors import CapsprepError
    from capsprep.train.config import PROFILES
    from capsprep.train.engine import fit as fit_module

    out, run = _train_copy(stores, tmp_path / "out"), tmp_path / "run"

    def epoch_that_reads_a_swapped_shard(*args, **kwargs):
        r = cli.capsprep("render", "--split", "train_val", "--overwrite", "--rotate", "--dataroot", synth_root,
                         "--out", out)
        assert r.returncode == 0, r.stderr
        raise CapsprepError(f"{out}/render/train_val.zarr is damaged: array target, shard 0: cannot reshape")

    monkeypatch.setattr(fit_module, "train_one_epoch", epoch_that_reads_a_swapped_shard)
    cfg = dataclasses.replace(PROFILES["quick"], epochs=1, batch_size=8, max_train_samples=16, max_val_samples=8,
                              model=dataclasses.replace(PROFILES["quick"].model, name="states"))
    with pytest.raises(CapsprepError, match="changed under this run during epoch 1"):
        fit_module.fit(out, run, cfg, progress=False)


@pytest.mark.slow  # the same with a real fit process and a render beside it
def test_a_store_rendered_again_during_fit_stops_the_run_in_one_line(stores, synth_root, tmp_path):
    out, run = _train_copy(stores, tmp_path / "out"), tmp_path / "run"
    fit = subprocess.Popen([sys.executable, "-c", "from capsprep.train.cli import main; main()", "fit",
                            "--model", "states", "--epochs", "500", "--batch-size", "8", "--max-train-samples", "16",
                            "--max-val-samples", "8", "--out", str(out), "--run-dir", str(run)],
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 120
        while not (run / "last.pt").exists() and fit.poll() is None and time.time() < deadline:
            time.sleep(0.05)
        assert (run / "last.pt").exists(), fit.stderr.read() if fit.poll() is not None else "no checkpoint"
        r = cli.capsprep("render", "--split", "train_val", "--overwrite", "--rotate", "--dataroot", synth_root,
                         "--out", out)
        assert r.returncode == 0, r.stderr
        rc = fit.wait(timeout=120)
    finally:
        fit.kill()
    err = fit.stderr.read()
    assert rc == 2 and "changed under this run" in err and len(err.strip().splitlines()) == 1, err[-2000:]


def test_resume_and_eval_refuse_a_checkpoint_of_stores_rendered_again(stores, synth_root, tmp_path):
    import dataclasses

    from capsprep.pipeline.errors import CapsprepError
    from capsprep.train.config import PROFILES
    from capsprep.train.engine.fit import fit

    out, run = _train_copy(stores, tmp_path / "out"), tmp_path / "run"
    cfg = dataclasses.replace(PROFILES["quick"], epochs=2, batch_size=8, max_train_samples=16, max_val_samples=8,
                              model=dataclasses.replace(PROFILES["quick"].model, name="states"))
    fit(out, run, cfg, progress=False, stop_after=1)
    r = cli.capsprep("render", "--split", "train", "--overwrite", "--rotate", "--dataroot", synth_root, "--out", out)
    assert r.returncode == 0, r.stderr
    with pytest.raises(CapsprepError, match="rendered again since"):
        fit(out, run, cfg, resume=True, progress=False)
    r = cli.capstrain("eval", "--out", out, "--run-dir", run)
    assert r.returncode == 2 and "--allow-changed-stores" in one_line(r)
    assert cli.capstrain("eval", "--out", out, "--run-dir", run, "--allow-changed-stores").returncode == 0
    res = fit(out, run, cfg, resume=True, progress=False, allow_changed_stores=True)
    assert [h["epoch"] for h in res["history"]] == [2]


def _store_copy(tiny_out: Path, tmp_path: Path) -> Path:
    out = tmp_path / "out"
    shutil.copytree(tiny_out, out, ignore=shutil.ignore_patterns(".locks"))
    return out


def _rewrite_target_as_float64(out: Path) -> None:
    import zarr

    grp = zarr.open_group(out / "render" / "val.zarr", mode="r+")
    n = grp["target"].shape[0]
    old = grp["target"][:]
    del grp["target"]
    grp.create_array("target", shape=(n, 6, 2), dtype="float64", chunks=(n, 6, 2))[:] = old[:, :6]


@pytest.mark.parametrize("damage, why", [
    (_rewrite_target_as_float64, "array target is float64"),
    (lambda out: (out / "render" / "val.zarr" / "zarr.json").write_text('{"zarr_format": 3, "node'), "unreadable"),
    (lambda out: (out / "render" / "val.zarr" / "zarr.json").unlink(), "unreadable"),
    (lambda out: _extra_index_row(out), "rows"),
])
def test_a_store_that_does_not_match_its_schema_is_one_line_for_every_reader(tiny_root, tiny_out, tmp_path,
                                                                          damage, why):
    out = _store_copy(tiny_out, tmp_path)
    damage(out)
    for r in (capsprep_here("verify", "--split", "val", root=tiny_root, out=out),
              capsprep_here("show", "--split", "val", "--index", "0", root=tiny_root, out=out),
              cli.capstrain("fit", "--model", "states", "--epochs", "1", "--train-split", "val",
                            "--val-split", "holdout", "--out", out, "--run-dir", tmp_path / "run")):
        assert r.returncode == 2 and why in r.stderr and "Traceback" not in r.stderr, r.stderr[-2000:]
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr


def _extra_index_row(out: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = out / "render" / "val.index.parquet"
    table = pq.read_table(path)
    pq.write_table(pa.concat_tables([table, table.slice(0, 1)]), path)


# --- 4. never pass absurd data silently -------------------------------------------------------------------

def _copy_root(tiny_root: Path, tmp_path: Path) -> Path:
    root = tmp_path / "root"
    shutil.copytree(tiny_root, root, symlinks=True)
    return root


def _table(root: Path, name: str) -> list:
    return json.loads((root / "v1.0-trainval" / f"{name}.json").read_text())


def _write(root: Path, name: str, records: list) -> None:
    (root / "v1.0-trainval" / f"{name}.json").write_text(json.dumps(records))


def _current_annotation(root: Path, split: str = "val") -> tuple[list, int]:
    """(sample_annotation records, position of the current annotation of the split's first entry)."""
    from nuscenes.eval.prediction.splits import get_prediction_challenge_split

    inst, sample = get_prediction_challenge_split(split, str(root))[0].split("_")
    anns = _table(root, "sample_annotation")
    return anns, next(i for i, a in enumerate(anns) if a["instance_token"] == inst and a["sample_token"] == sample)


def test_a_feature_without_spread_is_left_unscaled_and_said_so(tiny_root, tiny_out, tmp_path):
    import numpy as np

    from capsprep.train.data.stream import ShardStream, load_split

    out = _store_copy(tiny_out, tmp_path)
    stats = json.loads((out / "states" / "stats-train.json").read_text())
    assert min(stats["std"]) < 1e-3  # the tiny dataroot's train split: vehicles that never move in y
    r = capsprep_here("states", "--split", "val", "--overwrite", root=tiny_root, out=out)
    assert r.returncode == 0 and "left unscaled (divided by 1)" in r.stdout, r.stdout
    z = np.concatenate([s.numpy() for _, _, s, _ in ShardStream(load_split(out, "val"), shuffle=False, images=False)])
    assert np.abs(z).max() < 1e3  # divided by 1e-6 before: 1.1e7
    assert stats["unscaled"] and all(stats["scale"][stats["features"].index(f)] == 1.0 for f in stats["unscaled"])


@pytest.mark.parametrize("break_it, reason", [
    (lambda a: a.update(translation=[1e30, 1e30, 0.0]), "implausible_pose"),
    (lambda a: a.update(translation=[a["translation"][0] + 900.0, *a["translation"][1:]]), "implausible_pose"),
    (lambda a: a.update(rotation=[0.0, 0.0, 0.0, 0.0]), "bad_rotation"),
    (lambda a: a.update(rotation=[1.0, 0.0, 0.0]), "bad_rotation"),
    (lambda a: a.update(size=[2.0, -4.0, 1.5]), "bad_size"),
    (lambda a: a.update(translation=[float("nan"), 0.0, 0.0]), "nonfinite_pose"),
    ("repeat", "nonmonotonic_time"),
])
def test_an_absurd_annotation_skips_its_entries_with_a_reason(tiny_root, tmp_path, break_it, reason):
    import numpy as np
    import pyarrow.parquet as pq

    root = _copy_root(tiny_root, tmp_path)
    anns, i = _current_annotation(root)
    if break_it == "repeat":  # the same annotation twice (another token): a step of dt = 0
        anns.insert(i + 1, {**anns[i], "token": "f" * 32})
    else:
        break_it(anns[i])
    _write(root, "sample_annotation", anns)
    out = tmp_path / "out"
    r = capsprep_here("tracks", "--split", "val", root=root, out=out)
    assert r.returncode == 0, r.stderr
    assert f"{reason} " in r.stdout, r.stdout
    from capsprep.pipeline.store.parquet import column_array

    table = pq.read_table(out / "tracks" / "val.parquet")
    for col in ("past_xy", "future_xy", "past_yaw", "size_wlh"):
        assert np.isfinite(column_array(table, col)).all()
    assert (np.diff(column_array(table, "future_t_us"), axis=1) > 0).all()


def test_a_split_entry_without_its_separator_is_skipped_not_a_traceback(tiny_root, tmp_path):
    root = _copy_root(tiny_root, tmp_path)
    path = root / "maps" / "prediction" / "prediction_scenes.json"
    from nuscenes.eval.prediction.splits import get_prediction_challenge_split

    first = get_prediction_challenge_split("val", str(root))[0]
    split = json.loads(path.read_text())
    scene = next(name for name, entries in split.items() if first in entries)
    split[scene] = ["no-separator-here", *split[scene]]
    path.write_text(json.dumps(split))
    r = capsprep_here("tracks", "--split", "val", root=root, out=tmp_path / "o")
    assert r.returncode == 0 and "unknown_token 1" in r.stdout, r.stderr + r.stdout


def _outputs_of(tiny_out: Path, tmp_path: Path) -> Path:
    """A copy of the tiny outputs claimed by the copied dataroot (`_copy_root`), whose maps a test breaks."""
    out = _store_copy(tiny_out, tmp_path)
    (out / "dataset.json").write_text(json.dumps({"dataroot": str((tmp_path / "root").resolve()),
                                                  "version": "v1.0-trainval"}))
    return out


def _map_json(root: Path, name: str = "boston-seaport") -> tuple[Path, dict]:
    path = root / "maps" / "expansion" / f"{name}.json"
    return path, json.loads(path.read_text())


@pytest.mark.parametrize("damage, why", [
    (lambda m: m["node"][0].update(x=2e7), "beyond any real city"),
    (lambda m: m.update(canvas_edge=[1e7, 1e7]), "no city's"),
])
def test_a_damaged_map_is_refused_in_one_line(tiny_root, tiny_out, tmp_path, damage, why):
    root, out = _copy_root(tiny_root, tmp_path), _outputs_of(tiny_out, tmp_path)
    before = digest(out)
    path, m = _map_json(root)
    damage(m)
    path.write_text(json.dumps(m))
    r = capsprep_here("render", "--split", "val", "--overwrite", root=root, out=out)
    assert r.returncode == 2 and why in one_line(r)
    assert digest(out) == before


def test_an_invalid_polygon_is_left_out_and_reported_with_its_area(tiny_root, tiny_out, tmp_path):
    from shapely.geometry import Polygon

    root, out = _copy_root(tiny_root, tmp_path), _outputs_of(tiny_out, tmp_path)
    path, m = _map_json(root)
    nodes = {n["token"]: n for n in m["node"]}
    poly = next(p for p in m["polygon"] if len(p["exterior_node_tokens"]) >= 4 and not p["holes"])
    ring = poly["exterior_node_tokens"]
    ring[0], ring[1] = ring[1], ring[0]  # a bow tie: the ring crosses itself
    assert not Polygon([(nodes[t]["x"], nodes[t]["y"]) for t in ring]).is_valid
    path.write_text(json.dumps(m))
    r = capsprep_here("render", "--split", "val", "--overwrite", root=root, out=out)
    assert r.returncode == 0, r.stderr
    assert "invalid polygons left out" in r.stdout and "m2)" in r.stdout, r.stdout


@pytest.mark.parametrize("args, why", [
    (["--extent-m", "100000"], "--extent-m"),
    (["--shard-samples", "100000000"], "--shard-samples"),
    (["--px-per-m", "1000"], "px a side"),
    (["--workers", "100000"], "--workers"),
])
def test_resource_options_are_bounded_before_any_work(tiny_root, tiny_out, tmp_path, args, why):
    out = _store_copy(tiny_out, tmp_path)
    before = digest(out)
    r = capsprep_here("render", "--split", "val", "--overwrite", *args, root=tiny_root, out=out)
    assert r.returncode == 2 and why in one_line(r)
    assert digest(out) == before


def test_no_more_worker_processes_than_tasks():
    from capsprep.pipeline.store.shards import run_tasks

    pids = run_tasks(_pid, [0, 1], workers=24, desc="", progress=False, total=2, size=lambda r: 1)
    assert len(set(pids)) <= 2


def _pid(_task) -> int:
    time.sleep(0.2)  # long enough that every pool process would take a task
    return os.getpid()


# --- 5. prove it stays that way: the dataroot fuzzed ------------------------------------------------------

FUZZED = ("sample_annotation", "sample_annotation", "sample_annotation", "sample", "instance", "category", "scene",
          "log", "prediction_scenes")
ODD = (float("nan"), float("inf"), -float("inf"), 1e30, -1e30, -1.0, 0.0)
PIPELINE = (("tracks", "train"), ("tracks", "val"), ("states", "train"), ("states", "val"), ("render", "val"),
            ("baselines", "val"))


def _mutations():
    from hypothesis import strategies as st

    one = st.tuples(st.sampled_from(FUZZED), st.integers(0, 10**6), st.integers(0, 10**6),
                    st.sampled_from(("number", "string", "drop", "duplicate", "reorder")), st.sampled_from(ODD))
    return st.lists(one, min_size=1, max_size=3)


def _mutate(root: Path, mutations) -> None:
    """Each (table, record, key, how, value): a number (or a number in a list) becomes an odd value, a string is
    emptied, a key dropped, a record duplicated, or the table reversed. Records are drawn from the annotations
    and samples that the splits' entries use, so that a mutation reaches what the stages read."""
    from nuscenes.eval.prediction.splits import get_prediction_challenge_split

    used = {e.split("_")[0] for s in ("train", "val") for e in get_prediction_challenge_split(s, str(root))}
    for table, i, j, how, value in mutations:
        path = (root / "maps" / "prediction" / "prediction_scenes.json" if table == "prediction_scenes"
                else root / "v1.0-trainval" / f"{table}.json")
        doc = json.loads(path.read_text())
        records = doc if isinstance(doc, list) else [{"scene": k, "entries": v} for k, v in doc.items()]
        pool = [k for k, r in enumerate(records) if table != "sample_annotation" or r.get("instance_token") in used]
        k = pool[i % len(pool)]
        rec = records[k]
        key = sorted(rec)[j % len(rec)]
        if how == "reorder":
            records.reverse()
        elif how == "duplicate":
            records.insert(k, json.loads(json.dumps(rec)))
        elif how == "drop":
            del rec[key]
        elif how == "string" and isinstance(rec[key], str):
            rec[key] = ""
        elif how == "string" and isinstance(rec[key], list) and rec[key] and isinstance(rec[key][0], str):
            rec[key][j % len(rec[key])] = ""
        elif isinstance(rec[key], (int, float)) and not isinstance(rec[key], bool):
            rec[key] = value
        elif isinstance(rec[key], list) and rec[key] and all(isinstance(v, (int, float)) for v in rec[key]):
            rec[key][j % len(rec[key])] = value
        if not isinstance(doc, list):
            doc = {r["scene"]: r["entries"] for r in records if "scene" in r and "entries" in r}
        else:
            doc = records
        path.write_text(json.dumps(doc))


def _outputs_finite(out: Path) -> None:
    import numpy as np
    import pyarrow.parquet as pq
    import zarr

    from capsprep.pipeline.store.parquet import column_array

    for path in out.glob("*/*.parquet"):
        table = pq.read_table(path)
        for name, typ in zip(table.column_names, table.schema.types):
            if "double" in str(typ) or "float" in str(typ):
                assert np.isfinite(column_array(table, name)).all(), f"{path}: {name} is not finite"
    for store in out.glob("render/*.zarr"):
        grp = zarr.open_group(store, mode="r")
        ok = grp["issue"][:] == 0
        for name in ("states", "target", "origin"):
            assert np.isfinite(grp[name][:][ok]).all(), f"{store}: {name} is not finite"


def _fuzz_once(tiny_root: Path, tiny_out: Path, mutations) -> None:
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        root = _copy_root(tiny_root, tmp)
        out = _outputs_of(tiny_out, tmp)
        _mutate(root, mutations)
        for stage, split in PIPELINE:
            before = digest(out)
            r = capsprep_here(stage, "--split", split, "--overwrite", root=root, out=out)
            if r.returncode != 0:  # refused: one line, and everything written before is as it was
                assert r.returncode in (1, 2) and len(r.stderr.strip().splitlines()) == 1, r.stderr[-3000:]
                after = digest(out)
                assert "Traceback" not in r.stderr and {p: after.get(p) for p in before} == before, r.stderr
                assert not [p for p in out.rglob("*") if ".tmp-" in p.name], r.stderr
                return
            assert "Traceback" not in r.stderr, r.stderr[-3000:]
            _outputs_finite(out)


def _fuzz_test(max_examples: int):
    from hypothesis import HealthCheck, given, settings

    @settings(max_examples=max_examples, deadline=None, suppress_health_check=list(HealthCheck))
    @given(mutations=_mutations())
    def run(tiny_root, tiny_out, mutations):
        _fuzz_once(tiny_root, tiny_out, mutations)

    return run


def test_every_stage_on_a_fuzzed_dataroot_succeeds_or_refuses_in_one_line(tiny_root, tiny_out):
    _fuzz_test(max_examples=4)(tiny_root, tiny_out)


@pytest.mark.slow
def test_every_stage_on_a_fuzzed_dataroot_succeeds_or_refuses_in_one_line_long(tiny_root, tiny_out):
    _fuzz_test(max_examples=80)(tiny_root, tiny_out)
