"""Outputs a group can read: every file a stage or the trainer writes ends at 0666 less the umask, every folder at
0777 less it, as `open()` and `mkdir()` give them, although each is made under a private temporary name first."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from capsprep.pipeline.errors import CapsprepError
from tests import cli


def wrong_modes(root: Path, umask: int) -> list[str]:
    """Every file and folder under `root` whose mode is not what open() / mkdir() give under `umask`."""
    bad = []
    for path in [root, *root.rglob("*")]:
        if path.is_symlink():
            continue
        mode = stat.S_IMODE(path.stat().st_mode)
        want = (0o777 if path.is_dir() else 0o666) & ~umask
        if path.is_file() and mode & 0o111:  # an executable bit is never ours to drop
            want |= mode & 0o111 & ~umask
        if mode != want:
            bad.append(f"{path.relative_to(root)} {oct(mode)} (want {oct(want)})")
    return bad


@pytest.fixture
def umask(request):
    old = os.umask(request.param)
    yield request.param
    os.umask(old)


@pytest.mark.slow  # every stage twice; make test checks the helpers themselves (below)
@pytest.mark.parametrize("umask", [0o022, 0o077], indirect=True, ids=["022", "077"])
def test_every_stage_the_map_cache_and_a_run_dir_write_as_the_umask_allows(tiny_root, tmp_path, umask):
    out, run = tmp_path / "out", tmp_path / "run"
    steps = [*(("tracks", "--split", s) for s in ("train", "train_val", "val")),
             *(("states", "--split", s) for s in ("train", "train_val", "val")),
             *(("render", "--split", s) for s in ("train", "train_val", "val")),
             ("baselines", "--split", "val"), ("input-representation", "--split", "val", "--resolution", "1"),
             ("trajectory-sets", "--split", "train_val", "--epsilon", "8"), ("crops", "--crops", "40"),
             ("show", "--split", "val", "--index", "0"), ("verify", "--split", "val")]
    for args in steps:
        r = cli.capsprep(*args, "--dataroot", tiny_root, "--out", out)
        assert r.returncode == 0, (args, r.stderr)
    fit = ("fit", "--out", out, "--run-dir", run, "--train-split", "train_val", "--val-split", "train", "--epochs",
           "1", "--max-train-samples", "32", "--device", "cpu")
    for args in (fit, ("eval", "--out", out, "--run-dir", run), ("predict", "--out", out, "--run-dir", run)):
        r = cli.capstrain(*args)
        assert r.returncode == 0, (args, r.stderr)
    assert any((out / "map_cache").iterdir())  # the map cache is among what is checked
    assert wrong_modes(out, umask) == [] and wrong_modes(run, umask) == []


@pytest.mark.parametrize("command, dangling", [
    ("pretrain-map", False), *(pytest.param(c, d, marks=pytest.mark.slow)
                               for c, d in (("fit", True), ("fit", False), ("pretrain-map", True)))])
def test_a_link_planted_at_metrics_jsonl_is_never_written_through(tiny_root, tmp_path, command, dangling):
    out, run = tmp_path / "out", tmp_path / "run"
    steps = [("tracks", "--split", "train_val"), ("tracks", "--split", "train"), ("states", "--split", "train"),
             ("states", "--split", "train_val"), ("render", "--split", "train_val"), ("render", "--split", "train")]
    for args in steps if command == "fit" else [("crops", "--crops", "40")]:
        assert cli.capsprep(*args, "--dataroot", tiny_root, "--out", out).returncode == 0
    victim = tmp_path / "victim.txt"
    if not dangling:
        victim.write_text("the user's own file\n")
    run.mkdir()
    if command == "pretrain-map":
        (run / "pretrain.json").write_text("{}")  # an earlier pretrain-map's folder, which it may reuse
    (run / "metrics.jsonl").symlink_to(victim)
    args = (("fit", "--out", out, "--train-split", "train_val", "--val-split", "train", "--max-train-samples", "16")
            if command == "fit" else ("pretrain-map", "--crops", out)) + ("--run-dir", run, "--epochs", "1",
                                                                         "--device", "cpu")
    cli.capstrain(*args)
    assert (victim.read_text() == "the user's own file\n") if not dangling else not victim.exists()


@pytest.mark.parametrize("umask", [0o022, 0o002, 0o077], indirect=True, ids=["022", "002", "077"])
def test_every_atomic_write_and_temporary_name_ends_at_the_umasks_mode(tmp_path, umask):
    from capsprep.pipeline.store import atomic

    atomic.write_text(tmp_path / "a.json", "{}")
    atomic.append_text(tmp_path / "m.jsonl", "{}\n")
    (tmp_path / "planted").symlink_to(tmp_path / "nowhere")  # append_text refuses a link, dangling or not
    with pytest.raises(CapsprepError, match="is a symbolic link"):
        atomic.append_text(tmp_path / "planted", "{}\n")
    assert not (tmp_path / "nowhere").exists()
    (tmp_path / "planted").unlink()
    with atomic.atomic_dir(tmp_path / "store") as d:
        (d / "x").write_text("1")
    fd, name = atomic.new_file(tmp_path, ".marker-")
    os.close(fd)
    scratch = atomic.private_dir(tmp_path, ".scratch-")
    assert stat.S_IMODE(scratch.stat().st_mode) == 0o700  # ours alone while it is filled
    atomic.rename_into_place(scratch, tmp_path / "filled")
    made = [b for b in wrong_modes(tmp_path, umask) if not b.startswith(". ")]  # the folder itself is pytest's
    assert made == [] and len(list(tmp_path.iterdir())) == 5


def _pipeline(root: Path, out: Path, run: Path) -> list:
    """The tiny dataroot through every stage and a fit, eval and predict: each command's result."""
    steps = [*(("tracks", "--split", s) for s in ("train", "train_val", "val")),
             *(("states", "--split", s) for s in ("train", "train_val", "val")),
             *(("render", "--split", s) for s in ("train", "train_val", "val")),
             ("baselines", "--split", "val"), ("input-representation", "--split", "val", "--resolution", "1"),
             ("trajectory-sets", "--split", "train_val", "--epsilon", "8"), ("crops", "--crops", "40"),
             ("show", "--split", "val", "--index", "0")]
    done = [cli.capsprep(*a, "--dataroot", root, "--out", out) for a in steps]
    fit = ("fit", "--out", out, "--run-dir", run, "--train-split", "train_val", "--val-split", "train", "--epochs",
           "1", "--max-train-samples", "32", "--device", "cpu")
    for args in (fit, ("eval", "--out", out, "--run-dir", run), ("predict", "--out", out, "--run-dir", run)):
        done.append(cli.capstrain(*args))
    return done


@pytest.mark.slow  # the whole tiny pipeline twice
def test_a_link_planted_at_every_name_a_command_writes_is_never_written_through(tiny_root, tmp_path):
    first = tmp_path / "first"
    assert all(r.returncode == 0 for r in _pipeline(tiny_root, first / "out", first / "run"))
    names = [p.relative_to(first) for p in first.rglob("*") if p.is_file() and ".locks" not in p.parts]
    victim = tmp_path / "victim.txt"
    victim.write_text("the user's own file\n")
    again = tmp_path / "again"
    for rel in names:  # every file name of the first run, a link to the user's file in the second
        (again / rel).parent.mkdir(parents=True, exist_ok=True)
        (again / rel).symlink_to(victim)
    for r in _pipeline(tiny_root, again / "out", again / "run"):
        assert "Traceback" not in r.stderr and (r.returncode == 0 or len(r.stderr.strip().splitlines()) == 1)
    assert victim.read_text() == "the user's own file\n" and sorted(p.name for p in tmp_path.iterdir()) == [
        "again", "first", "victim.txt"]
