"""Trust: the tool destroys nothing it did not make, runs no code from a file, trains on no store that
changed under it, and passes no absurd value on silently (docs/threat-model.md). Each test is a case a
careful user or a reviewer reproduced: what they did, and what they must see."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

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
    code = ("from pipeline.cli import synth; from pipeline.config import EMBEDDED_DATAROOT, DEFAULT_DATAROOT; "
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


@pytest.mark.parametrize("var", ["OUT", "RUN", "DATAROOT", "VERSION", "IS_EMBEDDED"])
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


def test_make_clean_removes_an_output_folder_of_ours(tmp_path):
    ours = tmp_path / "processed"
    (ours / "tracks").mkdir(parents=True)
    (ours / "dataset.json").write_text("{}")
    r = subprocess.run(["make", "--no-print-directory", "-f", str(REPO / "Makefile"), "clean", f"OUT={ours}",
                        f"DATAROOT={tmp_path / 'elsewhere'}"], cwd=tmp_path, capture_output=True, text=True)
    assert r.returncode == 0 and not ours.exists(), r.stderr


def test_a_symlinked_lock_is_refused_and_its_target_untouched(tiny_root, tmp_path):
    out, victim = tmp_path / "out", tmp_path / "victim"
    victim.write_text("precious")
    (out / ".locks").mkdir(parents=True)
    (out / ".locks" / "tracks-val.lock").symlink_to(victim)
    r = capsprep_here("tracks", "--split", "val", root=tiny_root, out=out)
    assert r.returncode == 2 and "symbolic link" in one_line(r)
    assert victim.read_text() == "precious" and not (out / "tracks").exists()


def test_a_symlink_at_an_old_temporary_name_is_never_written_through(tmp_path):
    from pipeline.store.atomic import write_text

    victim = tmp_path / "victim"
    victim.write_text("precious")
    for name in (f".a.json.tmp-{os.getpid()}", ".a.json.tmp-0"):  # the predictable names of before
        (tmp_path / name).symlink_to(victim)
    write_text(tmp_path / "a.json", "new")
    assert victim.read_text() == "precious" and (tmp_path / "a.json").read_text() == "new"


def test_a_kill_between_the_two_renames_of_swap_in_is_repaired_by_the_rerun(tiny_root, tiny_out, tmp_path):
    from pipeline.store import layout
    from pipeline.store.readers import open_store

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
