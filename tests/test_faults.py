"""Faults: a write that fails, a second run at once, an interruption. Each gives one line and loses nothing.

Write failures are real ones from the OS, not mocks: a per-process file-size limit (RLIMIT_FSIZE,
which needs no privileges: every write past it fails with EFBIG), and where this machine may mount
one, a tiny tmpfs that really fills up (ENOSPC) and a read-only one (EROFS).
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import os
import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zarr

from capsprep.pipeline.errors import describe_os_error, os_error_in
from capsprep.pipeline.store.atomic import atomic_file, write_text
from capsprep.pipeline.store.lock import output_lock

from . import cli

CLI = [sys.executable, "-c", "from capsprep.pipeline.cli import main; main()"]


def fsize_limit(nbytes: int | None):
    """A preexec_fn: every write past `nbytes` in a file fails with EFBIG (None: no limit)."""
    def limit():
        if nbytes is not None:
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # EFBIG instead of being killed
            resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, nbytes))

    return limit


def capsprep(*args, root: Path, out: Path, fsize: int | None = None, **kw) -> subprocess.CompletedProcess:
    """A capsprep process: for what needs one of its own (a file-size limit, another lock holder)."""
    return subprocess.run([*CLI, *args, "--dataroot", str(root), "--out", str(out)], capture_output=True,
                          text=True, preexec_fn=fsize_limit(fsize), **kw)


def capsprep_here(*args, root: Path, out: Path) -> cli.Result:
    """The same command in this process (tests/cli.py): the same status and stderr, no start-up."""
    return cli.capsprep(*args, "--dataroot", root, "--out", out)


def digest(tree: Path) -> dict[str, str]:
    """Content hash of every visible file (hidden paths hold resumable progress and locks)."""
    return {str(p.relative_to(tree)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(tree.rglob("*")) if p.is_file()
            and not any(part.startswith(".") for part in p.relative_to(tree).parts)}


def leftovers(tree: Path) -> list[Path]:
    return [p for p in tree.rglob("*") if ".tmp-" in p.name]


def one_line(r) -> str:
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr[-2000:]
    return lines[0]


STAGES = {"tracks": ("tracks", "--split", "val", "--overwrite"),
          "states": ("states", "--split", "val", "--overwrite"),
          "render": ("render", "--split", "val", "--overwrite"),
          "baselines": ("baselines", "--split", "val", "--overwrite")}


@pytest.mark.parametrize("stage", list(STAGES))
def test_a_write_that_fails_mid_stage_gives_one_line_and_keeps_every_earlier_output(stage, tiny_root, tiny_out):
    before = digest(tiny_out)
    r = capsprep(*STAGES[stage], root=tiny_root, out=tiny_out, fsize=4096)
    assert r.returncode == 1
    line = one_line(r)
    assert "file too large" in line and "EFBIG" in line and str(tiny_out) in line
    assert digest(tiny_out) == before
    assert not leftovers(tiny_out)


def test_a_first_run_whose_cache_write_fails_gives_one_line_and_no_finaliser_traceback(tiny_root, tmp_path):
    """The annotation cache (a folder of .npy) is tracks' first write (np.savez once left its ZipFile open on a
    failed write, and its finaliser printed "ValueError: seek of closed file" at exit)."""
    r = capsprep("tracks", "--split", "val", root=tiny_root, out=tmp_path / "o", fsize=4096)
    assert r.returncode == 1 and "EFBIG" in one_line(r) and "annotations-" in r.stderr
    assert not leftovers(tmp_path)


def test_out_as_a_regular_file_is_one_line_and_the_file_is_kept(tiny_root, tmp_path):
    f = tmp_path / "not-a-folder"
    f.write_text("mine")
    r = capsprep_here("tracks", "--split", "val", root=tiny_root, out=f)
    assert r.returncode != 0 and "is a file, not a folder" in one_line(r)
    assert f.read_text() == "mine"


def test_out_below_a_regular_file_is_one_line(tiny_root, tmp_path):
    f = tmp_path / "file"
    f.write_text("mine")
    r = capsprep_here("tracks", "--split", "val", root=tiny_root, out=f / "sub")
    assert r.returncode == 1 and "ENOTDIR" in one_line(r)


def test_the_os_error_is_found_behind_a_library_error_and_named_in_words():
    # pyarrow closing a file after ENOSPC raises "seek of closed file": the cause is the OSError.
    try:
        try:
            raise OSError(errno.ENOSPC, "No space left on device", "/out/tracks/.val.parquet.tmp-1")
        except OSError:
            raise ValueError("seek of closed file")  # noqa: B904 -- implicit chaining, as pyarrow does
    except ValueError as e:
        err = os_error_in(e)
    assert describe_os_error(err) == "disk full (ENOSPC) at /out/tracks/.val.parquet.tmp-1"


def test_an_atomic_write_that_fails_removes_its_temporary_and_keeps_the_old_file(tmp_path):
    path = tmp_path / "a.json"
    path.write_text("old")
    with pytest.raises(OSError):
        with atomic_file(path) as tmp:
            tmp.write_text("half")
            raise OSError(errno.ENOSPC, "No space left on device", str(tmp))
    assert path.read_text() == "old" and not leftovers(tmp_path)
    write_text(path, "new")
    assert path.read_text() == "new"


def _mount_tmpfs(where: Path, size: str, ro: bool = False) -> None:
    where.mkdir(parents=True, exist_ok=True)
    opts = f"size={size}" + (",ro" if ro else "")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(where)], capture_output=True)
    if r.returncode != 0:
        pytest.skip("cannot mount a tmpfs here (needs CAP_SYS_ADMIN); RLIMIT_FSIZE covers write failures")


def test_a_disk_that_fills_up_during_tracks_says_disk_full(tiny_root, tiny_out, tmp_path):
    mnt = tmp_path / "small"
    _mount_tmpfs(mnt, "256k")
    try:
        out = mnt / "out"
        shutil.copytree(tiny_out / "tracks", out / "tracks")
        (mnt / "filler").write_bytes(b"\0" * (os.statvfs(mnt).f_bavail * os.statvfs(mnt).f_frsize - 2048))
        before = digest(out)
        r = capsprep_here("tracks", "--split", "val", "--overwrite", root=tiny_root, out=out)
        assert r.returncode == 1 and "disk full (ENOSPC)" in one_line(r)
        assert digest(out) == before and not leftovers(out)
    finally:
        subprocess.run(["umount", str(mnt)])


def test_a_read_only_out_says_so(tiny_root, tiny_out, tmp_path):
    mnt = tmp_path / "ro"
    _mount_tmpfs(mnt, "4m")
    try:
        shutil.copytree(tiny_out / "tracks", mnt / "tracks")
        subprocess.run(["mount", "-o", "remount,ro", str(mnt)], check=True)
        r = capsprep_here("tracks", "--split", "val", "--overwrite", root=tiny_root, out=mnt)
        assert r.returncode == 1 and "read-only file system (EROFS)" in one_line(r)
    finally:
        subprocess.run(["umount", str(mnt)])


def test_a_second_run_on_the_same_split_refuses_and_names_the_first(tiny_root, tiny_out):
    before = digest(tiny_out)
    with output_lock(tiny_out, "states-val"):
        r = capsprep("states", "--split", "val", "--overwrite", root=tiny_root, out=tiny_out)
    line = one_line(r)
    assert r.returncode == 2 and "already running" in line and f"pid {os.getpid()}" in line
    assert digest(tiny_out) == before
    # another split is not blocked by it
    with output_lock(tiny_out, "states-val"):
        assert capsprep("states", "--split", "train", root=tiny_root, out=tiny_out).returncode == 0


def test_a_lock_left_by_a_killed_run_does_not_block(tiny_root, tiny_out):
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time; from capsprep.pipeline.store.lock import output_lock\n"
        f"with output_lock({str(tiny_out)!r}, 'states-val'):\n"
        "    print('held', flush=True); time.sleep(60)")], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    assert capsprep("states", "--split", "val", root=tiny_root, out=tiny_out).returncode == 2
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    assert (tiny_out / ".locks" / "states-val.lock").exists()  # the file stays; the lock went with the process
    r = capsprep("states", "--split", "val", root=tiny_root, out=tiny_out)
    assert r.returncode == 0, r.stderr


@pytest.mark.parametrize("then", [OSError(errno.EBADF, "Bad file descriptor"), ValueError("I/O on closed file"),
                                  None])
@pytest.mark.parametrize("signalled, status", [("term", 143), ("int", 130)])
def test_an_error_raised_while_an_interrupt_unwinds_is_said_as_the_interrupt(signalled, status, then, capsys):
    """A signal lands anywhere: the cleanup it runs may fail in its turn (CI once saw EBADF after a SIGTERM).
    The user stopped the run, and that is the one line they get."""
    import click

    from capsprep.pipeline.errors import Interrupted, run_cli

    @click.group()
    def group():
        pass

    @group.command()
    def work():
        try:
            raise Interrupted() if signalled == "term" else KeyboardInterrupt()
        finally:
            if then is not None:
                raise then

    with pytest.raises(SystemExit) as e:
        run_cli(group, "capsprep", ["work"])
    assert e.value.code == status
    assert capsys.readouterr().err.strip().splitlines() == ["capsprep: interrupted: rerun to continue"]


def test_an_interrupt_while_zarrs_loop_is_busy_is_still_one_line_at_exit():
    """zarr's exit hook closes its event loop after a 0.2 s wait; a read cut off by the signal can keep the loop
    running past it, and closing a running loop prints a traceback at exit (CI saw it after a SIGTERM)."""
    code = """if True:
        import asyncio, time
        import click
        from zarr.core.sync import _get_loop
        from capsprep.pipeline.errors import Interrupted, run_cli

        async def busy():  # the loop's thread held, as a decode or a request in flight holds it
            time.sleep(2)

        @click.group()
        def group():
            pass

        @group.command()
        def work():
            asyncio.run_coroutine_threadsafe(busy(), _get_loop())
            time.sleep(0.1)
            raise Interrupted()

        run_cli(group, "capsprep", ["work"])
    """
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 143 and r.stderr.strip().splitlines() == ["capsprep: interrupted: rerun to continue"], \
        r.stderr


@pytest.mark.slow  # 7 s: a render in a subprocess, signalled; test_render's kill -9 and resume stays fast
@pytest.mark.parametrize("sig, status", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_an_interrupted_render_says_rerun_and_the_rerun_equals_a_clean_run(sig, status, stores, synth_root,
                                                                            tmp_path):
    out = tmp_path / "out"
    shutil.copytree(stores / "states", out / "states")
    proc = subprocess.Popen([*CLI, "render", "--split", "val", "--shard-samples", "64", "--dataroot",
                             str(synth_root), "--out", str(out)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    marks = out / "render" / ".val.zarr.partial" / ".committed"
    deadline = time.time() + 120
    while time.time() < deadline and not (marks.is_dir() and any(marks.iterdir())) and proc.poll() is None:
        time.sleep(0.02)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    if proc.returncode == 0:
        pytest.skip("the render finished before the signal arrived")
    assert proc.returncode == status and err.strip().splitlines() == ["capsprep: interrupted: rerun to continue"], \
        (proc.returncode, err[-3000:])
    assert not (out / "render" / "val.zarr").exists()
    r = cli.capsprep("render", "--split", "val", "--shard-samples", "64", "--dataroot", synth_root, "--out", out)
    assert r.returncode == 0, r.stderr  # the rerun needs no process of its own
    a, b = zarr.open_group(stores / "render" / "val.zarr"), zarr.open_group(out / "render" / "val.zarr")
    for name in ("layers", "states", "target", "history_len", "origin", "issue"):
        np.testing.assert_array_equal(a[name][:], b[name][:])


def _damaged_copy(tiny_out: Path, tmp_path: Path) -> Path:
    out = tmp_path / "out"
    shutil.copytree(tiny_out, out, ignore=shutil.ignore_patterns(".locks"))
    return out


def test_verify_passes_on_intact_outputs(tiny_root, tiny_out):
    r = capsprep_here("verify", "--split", "val", root=tiny_root, out=tiny_out)
    assert r.returncode == 0, r.stderr
    assert "all outputs are intact" in r.stdout and "checksum ok" in r.stdout


def test_a_flipped_byte_in_a_shard_is_caught_by_verify_and_by_every_reader(tiny_root, tiny_out, tmp_path):
    out = _damaged_copy(tiny_out, tmp_path)
    shard = next((out / "render" / "val.zarr" / "layers" / "c").rglob("*"))
    while shard.is_dir():
        shard = next(shard.iterdir())
    data = bytearray(shard.read_bytes())
    data[10] ^= 0xFF  # inside the first sample's chunk (chunks come first, the shard index last)
    shard.write_bytes(bytes(data))
    r = capsprep_here("verify", "--split", "val", root=tiny_root, out=out)
    assert r.returncode == 2 and "BAD" in r.stdout
    assert "array layers, shard 0 (rows 0-" in one_line(r)
    r = capsprep_here("show", "--split", "val", "--index", "0", root=tiny_root, out=out)
    line = one_line(r)
    assert r.returncode == 2 and "is damaged: array layers, shard 0" in line
    assert "capsprep render --split val" in line and f"--out {out} --overwrite" in line  # pasteable: this OUT
    from capsprep.pipeline.errors import CapsprepError
    from capsprep.train.data.stream import ShardStream, load_split

    with pytest.raises(CapsprepError, match="is damaged: array layers, shard 0"):
        next(iter(ShardStream(load_split(out, "val"), shuffle=False)))


def test_verify_reading_a_shards_layers_a_chunk_at_a_time_still_names_the_damaged_shard(
        tiny_out, tmp_path, monkeypatch):
    """verify decodes the layers in pieces held under the heap's mmap ceiling (`shards.per_read`): with one
    chunk a read, a flipped byte in the first chunk is still found and its shard named."""
    from capsprep.pipeline.store import readers, shards
    from capsprep.pipeline.tools.verify import check_store

    out = _damaged_copy(tiny_out, tmp_path)
    grp, index = readers.open_store(out, "val")
    assert check_store(out, grp, index, "val", readers.version_of(out, "render", "val")) == []
    shard = next((out / "render" / "val.zarr" / "layers" / "c").rglob("*"))
    while shard.is_dir():
        shard = next(shard.iterdir())
    data = bytearray(shard.read_bytes())
    data[10] ^= 0xFF
    shard.write_bytes(bytes(data))
    monkeypatch.setattr(shards, "READ_BYTES", 1)
    assert shards.per_read(grp["layers"], int(grp.attrs["shard_samples"])) < int(grp.attrs["shard_samples"])
    problems = check_store(out, grp, index, "val", readers.version_of(out, "render", "val"))
    assert len(problems) == 1 and "array layers, shard 0 (rows 0-" in problems[0]


def _rewrite_last_row(out: Path, name: str, change) -> None:
    """The store's last row of one array changed through zarr: its checksums stay right, its content is wrong."""
    import zarr

    arr = zarr.open_array(out / "render" / "val.zarr" / name, mode="r+")
    k = arr.shape[0] - 1
    arr[k] = change(arr[k])


@pytest.mark.parametrize("name, change, why", [
    ("issue", lambda v: v + 1 if v == 0 else 0, "the index's map_ok disagrees with the store's issue codes"),
    ("origin", lambda v: v + 1.0, "the index's x, y, yaw disagree with the store's origin"),
    ("states", lambda v: v * np.nan, "array states has non-finite values in unflagged rows"),
    ("states", lambda v: v * 0 + 1e9, "standardised states reach"),
])
def test_verify_finds_a_store_whose_content_contradicts_its_index_or_statistics_in_its_last_shard(
        tiny_root, tiny_out, tmp_path, name, change, why):
    # verify reads a shard at a time: what it finds in the last one is said as surely as in the first
    out = _damaged_copy(tiny_out, tmp_path)
    (out / "baselines" / "val.parquet").unlink()  # they belong to the store rendered again here
    r = capsprep_here("render", "--split", "val", "--shard-samples", "32", "--overwrite", root=tiny_root, out=out)
    assert r.returncode == 0, r.stderr
    import zarr

    issue = zarr.open_array(out / "render" / "val.zarr" / "issue", mode="r")
    assert issue.shape[0] > 2 * 32  # three shards: the last row is in the last one
    assert issue[issue.shape[0] - 1] == 0  # the last sample's map is whole: its states count
    _rewrite_last_row(out, name, change)
    r = capsprep_here("verify", "--split", "val", root=tiny_root, out=out)
    assert r.returncode == 2 and why in r.stdout + r.stderr, r.stdout + r.stderr


@pytest.mark.parametrize("change, why", [
    (lambda t: t.take(list(range(t.num_rows))[::-1]), "the render store's entries are not the states' entries"),
    (lambda t: t.slice(1), "states has"),
])
def test_verify_finds_a_states_table_whose_entries_are_not_the_stores(tiny_root, tiny_out, tmp_path, change, why):
    import pyarrow.parquet as pq

    out = _damaged_copy(tiny_out, tmp_path)
    path = out / "states" / "val.parquet"
    t = pq.read_table(path)
    pq.write_table(change(t).replace_schema_metadata(t.schema.metadata), path)  # the same rows, reordered / one less
    r = capsprep_here("verify", "--split", "val", root=tiny_root, out=out)
    assert r.returncode == 2 and why in r.stdout + r.stderr, r.stdout + r.stderr


def test_a_parquet_file_cut_in_half_is_caught_by_verify_and_the_next_stage(tiny_root, tiny_out, tmp_path):
    out = _damaged_copy(tiny_out, tmp_path)
    states = out / "states" / "val.parquet"
    states.write_bytes(states.read_bytes()[: states.stat().st_size // 2])
    before = digest(out)
    r = capsprep_here("render", "--split", "val", "--overwrite", root=tiny_root, out=out)
    line = one_line(r)
    assert r.returncode == 2 and "is damaged (truncated" in line and "capsprep states --split val" in line
    assert digest(out) == before
    r = capsprep_here("verify", "--split", "val", root=tiny_root, out=out)
    assert r.returncode == 2 and "states/val.parquet is damaged" in r.stdout


FIT = [sys.executable, "-c", "from capsprep.train.cli import main; main()", "fit", "--profile", "quick",
       "--epochs", "3", "--batch-size", "8", "--max-train-samples", "24", "--max-val-samples", "16",
       "--milestones", "2"]


def _fit(stores: Path, run: Path, *extra) -> subprocess.Popen:
    return subprocess.Popen([*FIT, "--out", str(stores), "--run-dir", str(run), *extra], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)


def _weights(path: Path) -> dict:
    from capsprep.train.engine import checkpoint

    return checkpoint.load(path)["model"]


@pytest.fixture(scope="module")
def clean_fit(stores, tmp_path_factory) -> Path:
    """The uninterrupted run every killed one is compared with (a process of its own, as they are)."""
    clean = tmp_path_factory.mktemp("clean-fit") / "run"
    assert _fit(stores, clean).wait() == 0
    return clean


@pytest.mark.slow
@pytest.mark.parametrize("delay", [0.0, 0.15, 0.4])
def test_fit_killed_at_any_moment_resumes_to_the_uninterrupted_weights(stores, clean_fit, tmp_path, delay):
    import torch

    clean, killed = clean_fit, tmp_path / "killed"
    proc = _fit(stores, killed)
    deadline = time.time() + 300
    while time.time() < deadline and not (killed / "last.pt").exists() and proc.poll() is None:
        time.sleep(0.01)
    time.sleep(delay)  # after the first checkpoint: during epoch 2, or while it writes one
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    r = _fit(stores, killed, "--resume")
    assert r.wait() == 0, r.stderr.read()
    # Equal to float rounding: across processes, CPU kernels may sum in another order (seen: 1e-5
    # at most after 2 resumed epochs, in 1 run of 3). Within one process a resume is bit-exact
    # (test_train.py::test_resume_continues_exactly).
    for name in ("last.pt", "best.pt"):
        a, b = _weights(clean / name), _weights(killed / name)
        assert all(torch.allclose(a[k].float(), b[k].float(), rtol=0, atol=1e-4) for k in a), name
    epochs = [__import__("json").loads(x)["epoch"] for x in (killed / "metrics.jsonl").read_text().splitlines()]
    assert epochs == [1, 2, 3]


@pytest.mark.slow
def test_fit_stopped_by_sigterm_says_rerun_and_resumes(stores, tmp_path):
    run = tmp_path / "run"
    proc = _fit(stores, run)
    deadline = time.time() + 300
    while time.time() < deadline and not (run / "last.pt").exists() and proc.poll() is None:
        time.sleep(0.01)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    if proc.returncode == 0:
        pytest.skip("the run finished before the signal arrived")
    assert proc.returncode == 143 and err.strip().splitlines() == ["capstrain: interrupted: rerun to continue"]
    assert _fit(stores, run, "--resume").wait() == 0


@pytest.mark.slow  # two renders at once; the lock's refusal alone is in make test
def test_two_renders_at_once_one_refuses_and_the_store_equals_a_clean_run(stores, synth_root, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(stores / "states", out / "states")
    cmd = [*CLI, "render", "--split", "val", "--shard-samples", "64", "--dataroot", str(synth_root), "--out", str(out)]
    procs = [subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = sorted((p.wait(timeout=300), p.stderr.read()) for p in procs)
    assert [rc for rc, _ in results] == [0, 2], results
    assert "render --split val is already running" in results[1][1]
    a, b = zarr.open_group(stores / "render" / "val.zarr"), zarr.open_group(out / "render" / "val.zarr")
    for name in ("layers", "states", "target", "history_len", "origin", "issue"):
        np.testing.assert_array_equal(a[name][:], b[name][:])


@pytest.mark.slow  # 6 s: a fit; the stages' failed writes stay fast
def test_a_checkpoint_write_that_fails_gives_one_line_and_leaves_no_checkpoint(stores, tmp_path):
    run = tmp_path / "run"
    # the states-only network: its checkpoint (~4 MB with Adam's moments) does not fit either, and it
    # trains without the map encoder's cost
    r = subprocess.run([*FIT, "--epochs", "1", "--model", "states", "--out", str(stores), "--run-dir", str(run)],
                       capture_output=True, text=True, preexec_fn=fsize_limit(256 * 1024))  # run files fit
    assert r.returncode == 1 and "file too large" in one_line(r) and ".pt" in r.stderr
    assert not (run / "last.pt").exists() and not (run / "best.pt").exists() and not leftovers(run)


def test_a_dead_workers_temporary_shard_never_reaches_the_final_store(tmp_path):
    from capsprep.pipeline.store.shards import leftovers, swap_in

    partial, final = tmp_path / ".val.zarr.partial", tmp_path / "val.zarr"
    (partial / ".committed").mkdir(parents=True)
    (partial / "zarr.json").write_text("{}")
    dead = partial / ".tmp-shard-5-22570" / "states" / "c" / "5" / "0" / "0"  # as a killed Dask worker left it
    dead.parent.mkdir(parents=True)
    dead.write_bytes(b"half a shard")
    (tmp_path / ".idx.tmp").write_text("index")
    swap_in(partial, final, tmp_path / ".idx.tmp", tmp_path / "val.index.parquet")
    assert sorted(p.name for p in final.iterdir()) == ["zarr.json"] and not leftovers(final)


def test_verify_names_files_in_a_store_that_are_not_its_own(tiny_root, tiny_out, tmp_path):
    out = _damaged_copy(tiny_out, tmp_path)
    stray = out / "render" / "val.zarr" / ".tmp-shard-0-4242" / "layers"
    stray.mkdir(parents=True)
    r = capsprep_here("verify", "--split", "val", root=tiny_root, out=out)
    assert r.returncode == 2 and ".tmp-shard-0-4242 (a dead worker's temporaries)" in r.stdout, r.stdout


@pytest.mark.slow
def test_a_render_with_forked_workers_ends_without_a_word_from_them(stores, synth_root, tmp_path):
    # The pool's shutdown sends its workers SIGTERM: with the parent's handler inherited, each printed a
    # traceback (seen in 3 of 6 runs, exit 0 and a complete store).
    for i in range(6):
        out = tmp_path / f"out{i}"
        shutil.copytree(stores / "states", out / "states")
        r = subprocess.run([*CLI, "render", "--split", "val", "--workers", "2", "--shard-samples", "32",
                            "--dataroot", str(synth_root), "--out", str(out)], capture_output=True, text=True)
        assert r.returncode == 0 and r.stderr.strip() == "", r.stderr[-2000:]


def readme_snippet(out: Path) -> str:
    """The README's "Reading the outputs" Python block, as written, on `out` instead of data/processed."""
    readme = (Path(__file__).parent.parent / "README.md").read_text()
    block = readme.split("## Reading the outputs", 1)[1].split("```python\n", 1)[1].split("```", 1)[0]
    return block.replace("data/processed", str(out)).replace("/val.", "/mini_val.")


@contextlib.contextmanager
def both_cores_busy():
    """Two processes that spin for as long as the block runs: the load under which an Arrow pool thread runs
    late enough to outlive the interpreter."""
    spin = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        yield
    finally:
        for p in spin:
            p.kill()
            p.wait()


def exits_of(code: str, times: int) -> list[tuple[int, str]]:
    """(exit status, stderr) of `code` in `times` fresh interpreters, one after another."""
    runs = [subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
            for _ in range(times)]
    return [(r.returncode, r.stderr[-300:]) for r in runs]


@pytest.mark.slow
def test_the_readmes_pandas_read_and_our_reader_never_abort_at_exit_under_load(rendered):
    # A read through a Python file handle (pandas' default for a local path) can abort the process at exit:
    # an Arrow pool thread frees the last buffer of Python bytes during interpreter shutdown (apache/arrow#34314;
    # docs/pipeline.md#parquet-from-pandas). Measured with both cores busy, 30 plain reads aborted 9 times, so 25
    # reads with that fault all pass by chance once in 7,000 (0.7 ** 25). The README reads through Arrow's file
    # system, and so does our reader; neither may abort.
    index = rendered / "render" / "mini_val.index.parquet"
    readme = readme_snippet(rendered) + "\nassert len(idx) > 0 and g['layers'].shape[0] == len(idx)\n"
    ours = (f"from capsprep.pipeline.store import parquet\n"
            f"assert parquet.read_table({str(index)!r}, 'render_index', 'x')[0].num_rows > 0\n")
    with both_cores_busy():
        results = exits_of(readme, 25) + exits_of(ours, 5)
    assert [rc for rc, _ in results] == [0] * 30, [err for rc, err in results if rc][:1]
