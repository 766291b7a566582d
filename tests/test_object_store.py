"""OUT on an object store: the stages and the trainer against a real S3 endpoint on 127.0.0.1.

moto's server speaks S3's HTTP API (conditional writes included), so s3fs talks to it as to AWS: the
endpoint and credentials come from the environment, as a user's would (AWS_ENDPOINT_URL, ...).
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import socket
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import zarr

from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.store import commit, location, readers, repository
from tests.cli import capsprep, capstrain

_BUCKETS = itertools.count()
ENV = ("AWS_ENDPOINT_URL", "AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_DEFAULT_REGION", "CAPSPREP_CACHE")


@pytest.fixture(scope="module")
def s3(tmp_path_factory):
    """An S3 endpoint for this module: moto's threaded server, its address in the environment (and this host's
    cache of a bucket's OUT in a temporary folder, not the user's ~/.cache)."""
    import logging

    from moto.server import ThreadedMotoServer

    logging.getLogger("werkzeug").setLevel(logging.WARNING)  # a line per request otherwise
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    saved = {k: os.environ.get(k) for k in ENV}
    os.environ.update({"AWS_ENDPOINT_URL": f"http://{host}:{port}", "AWS_ACCESS_KEY_ID": "testing",
                       "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1",
                       "CAPSPREP_CACHE": str(tmp_path_factory.mktemp("capsprep-cache"))})
    location._filesystem.cache_clear()  # made with the environment it was first asked in
    yield f"http://{host}:{port}"
    server.stop()
    for k, v in saved.items():
        os.environ.pop(k, None) if v is None else os.environ.__setitem__(k, v)
    location._filesystem.cache_clear()


@pytest.fixture
def bucket(s3):
    """A new, empty bucket: s3://capsprep-test-<n>."""
    name = f"capsprep-test-{next(_BUCKETS)}"
    location.filesystem(f"s3://{name}")[0].mkdir(name)
    return f"s3://{name}"


AZURITE = "3.37.0"  # the Makefile's AZURITE, which `make test` installs
# Azurite's well-known development account (published in its README): not a secret
DEV_ACCOUNT = "devstoreaccount1"
DEV_KEY = "Eby8vdM02xNOcqFlqUwJPLlmEtlCDXJ1OUzFT50uSRZ6IFsuFq2UVErCz4I6tq/K1SZFPTOtr/KBHBeksoGMGw=="


def _azurite() -> Path:
    """Azurite's blob server from the npm registry, beside the venv (`make test` installs it with the dev extra;
    installed here otherwise); skipped, saying why, where node or npm is missing or the registry cannot be
    reached."""
    import shutil
    import subprocess
    import sys

    cache = Path(sys.prefix) / f"azurite-{AZURITE}"
    exe = cache / "node_modules" / ".bin" / "azurite-blob"
    if exe.is_file():
        return exe
    if not (shutil.which("node") and shutil.which("npm")):
        pytest.skip("Azure's tests need node and npm (Azurite, the Azure Storage emulator, is an npm package)")
    r = subprocess.run(["npm", "install", "--prefix", str(cache), "--no-audit", "--no-fund", "--silent",
                        f"azurite@{AZURITE}"], capture_output=True, text=True, timeout=600)
    if r.returncode != 0 or not exe.is_file():
        pytest.skip(f"Azurite {AZURITE} could not be installed from the npm registry: {r.stderr.strip()[:120]}")
    return exe


def _free_port() -> int:
    """A port that nothing on 127.0.0.1 listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def _emulator(argv, env):
    """A cloud emulator's server on 127.0.0.1 (`argv(port)` starts it), up until the block ends, with `env(url)`'s
    variables set meanwhile; the filesystems made before or during it are dropped on both sides."""
    import subprocess
    import time

    port = _free_port()
    server = subprocess.Popen(argv(port), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    for _ in range(200):
        with socket.socket() as sock:
            if sock.connect_ex(("127.0.0.1", port)) == 0:
                break
        time.sleep(0.05)
    url = f"http://127.0.0.1:{port}"
    try:
        with pytest.MonkeyPatch.context() as mp:
            for k, v in env(url).items():
                mp.setenv(k, v)
            location._filesystem.cache_clear()  # made with the environment it was first asked in
            yield url
    finally:
        server.kill()  # its data is in memory or a temporary folder: nothing to flush
        server.wait()
        location._filesystem.cache_clear()


@pytest.fixture(scope="module")
def azure(tmp_path_factory):
    """An Azure Blob endpoint for this module: Azurite on 127.0.0.1, its connection string in the environment."""
    exe, data = _azurite(), tmp_path_factory.mktemp("azurite")
    with _emulator(lambda port: [str(exe), "--blobHost", "127.0.0.1", "--blobPort", str(port), "--location", str(data),
                                 "--silent", "--skipApiVersionCheck", "--loose"],
                   lambda url: {"AZURE_STORAGE_CONNECTION_STRING": f"DefaultEndpointsProtocol=http;AccountName="
                                f"{DEV_ACCOUNT};AccountKey={DEV_KEY};BlobEndpoint={url}/{DEV_ACCOUNT};"}) as url:
        yield url


@pytest.fixture(scope="module")
def gcs():
    """A GCS endpoint for this module: gcp-storage-emulator (GCS's JSON API, which gcsfs speaks) on 127.0.0.1,
    its address in STORAGE_EMULATOR_HOST (gcsfs's, and Google's SDKs', setting)."""
    import sys

    exe = Path(sys.executable).parent / "gcp-storage-emulator"
    with _emulator(lambda port: [str(exe), "start", "--host", "127.0.0.1", "--port", str(port), "--in-memory"],
                   lambda url: {"STORAGE_EMULATOR_HOST": url}) as url:
        yield url


@pytest.mark.slow  # an emulator's start and four stages; the fast suite keeps every stage to S3
def test_on_gcs_the_tables_are_the_folders_and_a_store_goes_to_icechunks_gcs_client(tiny_root, tiny_out, gcs):
    """The most faithful test here: gcsfs against a JSON-API emulator for every single object (the tables, the
    statistics), and the sharded store handed to Icechunk's GCS client, which talks GCS's XML API: no emulator on
    the registry serves it, so its commit is not tested here (docs/object-storage.md)."""
    from capsprep.pipeline.store import layout, parquet

    name = f"capsprep-test-{next(_BUCKETS)}"
    location.filesystem(f"gs://{name}")[0].mkdir(name)
    out = f"gs://{name}/out"
    for args in (("tracks", "--split", "train"), ("tracks", "--split", "val"), ("states", "--split", "train"),
                 ("states", "--split", "val")):
        r = capsprep(*args, "--dataroot", tiny_root, "--out", out)
        assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    for stage in ("tracks", "states"):
        a, _ = parquet.read_table(layout.table(tiny_out, stage, "val"), stage, "-")
        b, _ = parquet.read_table(layout.table(out, stage, "val"), stage, "-")
        assert a.equals(b), stage
    assert "GcsObjectStoreBackend(bucket=" + name in repr(repository.storage(f"{out}/render/val.zarr"))
    r = capsprep("render", "--split", "val", "--dataroot", tiny_root, "--out", out)  # the emulator has no XML API
    assert r.returncode != 0 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not location.filesystem(out)[0].exists(f"{name}/out/render")  # refused before any shard


# Azure in the slow suite: the fast one keeps every test's S3 run (the same code but for the storage's client)
@pytest.fixture(params=["s3", pytest.param("azure", marks=pytest.mark.slow)])
def remote(request):
    """A new, empty bucket on S3 (moto) or container on Azure (Azurite): s3://… or az://…"""
    name = f"capsprep-test-{next(_BUCKETS)}"
    scheme = "s3" if request.param == "s3" else "az"
    request.getfixturevalue("s3" if scheme == "s3" else "azure")
    location.filesystem(f"{scheme}://{name}")[0].mkdir(name)
    return f"{scheme}://{name}"


def _stages(root, out, split="val"):
    for args in (("tracks", "--split", "train"), ("tracks", "--split", split), ("states", "--split", "train"),
                 ("states", "--split", split), ("render", "--split", split), ("baselines", "--split", split)):
        r = capsprep(*args, "--dataroot", root, "--out", out)
        assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr


def _same_store(a_out, b_out, split="val"):
    ga, ia = readers.open_store(a_out, split)
    gb, ib = readers.open_store(b_out, split)
    for name in ("layers", "states", "target", "issue", "origin", "history_len"):
        np.testing.assert_array_equal(ga[name][:], gb[name][:], err_msg=name)
    pd.testing.assert_frame_equal(ia, ib)
    for k in ("inputs_hash", "n", "dims", "stats", "layer_names"):
        assert ga.attrs.get(k) == gb.attrs.get(k), k
    return ga, gb


def test_every_stage_to_a_bucket_gives_the_arrays_index_and_tables_of_a_folder(tiny_root, tiny_out, remote):
    bucket = remote
    out = f"{bucket}/out"
    _stages(tiny_root, out)
    ga, gb = _same_store(tiny_out, out)
    for stage in ("tracks", "states"):
        from capsprep.pipeline.store import layout, parquet

        a, _ = parquet.read_table(layout.table(tiny_out, stage, "val"), stage, "-")
        b, _ = parquet.read_table(layout.table(out, stage, "val"), stage, "-")
        assert a.equals(b), stage
    want = readers.read_baselines(tiny_out, "val", ga.attrs["store_id"])
    got = readers.read_baselines(out, "val", gb.attrs["store_id"])
    for m in want:
        np.testing.assert_allclose(got[m], want[m])
    # the published store is an Icechunk repository's main, read at its snapshot; its staging is gone; a rerun
    # has nothing to do and commits nothing
    store = f"{out}/render/val.zarr"
    tip = repository.tip(store)
    assert readers.version_of(out, "render", "val") == repository.pin(store, tip)
    assert repository.open_repository(store).readonly_session(snapshot_id=tip).store is not None
    fs, path = location.filesystem(store)
    assert not fs.exists(path.replace(".zarr", ".staging")) or not fs.find(path.replace(".zarr", ".staging"))
    r = capsprep("render", "--split", "val", "--dataroot", tiny_root, "--out", out)
    assert r.returncode == 0 and "(0 rendered now)" in r.stdout + r.stderr or "up to date" in r.stdout + r.stderr
    assert repository.tip(store) == tip


@pytest.mark.slow  # 5 s: forks; the fast suite keeps every stage to a bucket
def test_forked_render_workers_write_their_shards_to_the_bucket(tiny_root, tiny_out, remote):
    """Each forked worker makes its own connection (fsspec's asynchronous filesystems are not fork-safe)."""
    bucket = remote
    out = f"{bucket}/out"
    for args in (("tracks", "--split", "train"), ("tracks", "--split", "val"), ("states", "--split", "train"),
                 ("states", "--split", "val"), ("render", "--split", "val", "--workers", "2", "--shard-samples", "16")):
        r = capsprep(*args, "--dataroot", tiny_root, "--out", out)
        assert r.returncode == 0, r.stderr
    (ga, ia), (gb, ib) = readers.open_store(tiny_out, "val"), readers.open_store(out, "val")
    assert int(gb.attrs["n"]) > 16 and ia.entry.tolist() == ib.entry.tolist()  # more than one shard: both wrote
    for name in ("layers", "states", "target", "issue"):
        np.testing.assert_array_equal(ga[name][:], gb[name][:], err_msg=name)


def test_a_render_to_the_bucket_in_its_own_process_ends_without_a_word_from_its_clients(tiny_root, remote):
    """What an interpreter's exit says counts too: adlfs's asynchronous client once printed a traceback there
    (its finalizer had no loop to run on), after every command that wrote a store to Azure."""
    import subprocess
    import sys

    out = f"{remote}/out"
    for args in (("tracks", "--split", "train"), ("tracks", "--split", "val"), ("states", "--split", "train"),
                 ("states", "--split", "val")):
        assert capsprep(*args, "--dataroot", tiny_root, "--out", out).returncode == 0
    r = subprocess.run([str(Path(sys.executable).parent / "capsprep"), "render", "--split", "val", "--dataroot",
                        str(tiny_root), "--out", out, "--workers", "2", "--shard-samples", "32"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stderr.strip() == "", r.stderr
    assert int(readers.open_store(out, "val")[0].attrs["n"]) > 32


@pytest.mark.slow  # 10-12 s each: the fast suite keeps every stage to a bucket
def test_a_writer_killed_before_its_commit_leaves_readers_on_the_old_version_and_the_rerun_resumes(
        tiny_root, tiny_out, remote):
    bucket = remote
    from capsprep.pipeline.config import RenderConfig
    from capsprep.pipeline.stages.render import run_render

    out, fresh = f"{bucket}/out", f"{bucket}/fresh"
    store = f"{out}/render/val.zarr"
    _stages(tiny_root, out)
    old = readers.version_of(out, "render", "val")
    n = len(readers.open_store(out, "val")[1])
    cfg = RenderConfig(shard_samples=32)  # another config: a new version, replacing the published one
    with pytest.raises(CapsprepError, match="other options or inputs"):
        run_render(tiny_root, out, "val", cfg, progress=False)
    res = run_render(tiny_root, out, "val", cfg, overwrite=True, progress=False, limit_shards=1)  # killed
    assert res["complete"] is False and res["written"] == 32
    assert readers.version_of(out, "render", "val") == old  # main did not move: readers open the old version
    grp, _ = readers.open_store(out, "val")
    assert grp.attrs["shard_samples"] == 256
    killed = res["path"]
    res = run_render(tiny_root, out, "val", cfg, overwrite=True, progress=False)  # --overwrite starts anew
    assert res["complete"] and res["written"] == n
    new = readers.version_of(out, "render", "val")
    assert new != old and readers.open_at(new).attrs["shard_samples"] == 32
    # the version it replaced stays readable at its snapshot, with its index; the killed run's staging is not
    # this run's to delete
    assert readers.open_at(old).attrs["shard_samples"] == 256
    assert location.is_file(commit.index_object(f"{out}/render/val.index", dict(readers.open_at(old).attrs)))
    fs, _ = location.filesystem(store)
    assert fs.find(location.filesystem(killed)[1])

    # a run killed where nothing was published yet: the rerun resumes its staging, shard by shard
    for args in (("tracks", "--split", "train"), ("tracks", "--split", "val"), ("states", "--split", "train"),
                 ("states", "--split", "val")):
        assert capsprep(*args, "--dataroot", tiny_root, "--out", fresh).returncode == 0
    assert run_render(tiny_root, fresh, "val", cfg, progress=False, limit_shards=1)["written"] == 32
    r = capsprep("baselines", "--split", "val", "--dataroot", tiny_root, "--out", fresh)
    assert r.returncode != 0 and "render/val.zarr is missing" in r.stderr  # unpublished: not there for readers
    assert run_render(tiny_root, fresh, "val", cfg, progress=False, limit_shards=1)["written"] == 32
    assert run_render(tiny_root, fresh, "val", cfg, progress=False)["written"] == n - 64
    _same_store(out, fresh)
    staging = location.filesystem(f"{fresh}/render/val.staging")[1]
    assert not fs.exists(staging) or not fs.find(staging)  # published: its own staging deleted


def _tiny_store(path: Path, store_id: str) -> None:
    grp = zarr.open_group(path, mode="w", attributes={"store_id": store_id, "inputs_hash": "h", "schema_version": 3})
    grp.create_array("x", shape=(4,), dtype="int8", chunks=(4,))


@pytest.mark.parametrize("before", ["none", "published"])
def test_two_writers_at_once_one_commits_and_the_other_refuses_in_one_line(remote, before):
    bucket = remote
    store, index = f"{bucket}/o/render/val.zarr", f"{bucket}/o/render/val.index"
    write = lambda path: location.put_bytes(path, b"index")  # noqa: E731
    if before == "published":  # a version both start from
        c = commit.RepoCommit(store, index)
        c.up_to_date("h0", False)
        c.publish(c.open("h0", True, lambda p: _tiny_store(p, "ccc")), write)
    a, b = commit.RepoCommit(store, index), commit.RepoCommit(store, index)
    assert not a.up_to_date("h", before == "published") and not b.up_to_date("h", True)
    pa = a.open("h", True, lambda p: _tiny_store(p, "aaa"))
    pb = b.open("h", True, lambda p: _tiny_store(p, "bbb"))
    assert pa.url != pb.url  # each run stages its own
    b.publish(pb, write)
    with pytest.raises(CapsprepError, match="committed by another writer") as e:
        a.publish(pa, write)
    assert "\n" not in str(e.value)
    assert readers.open_at(repository.published(store)).attrs["store_id"] == "bbb"  # the winner's, untouched
    assert len(list(repository.open_repository(store).ancestry(branch="main"))) == (3 if before == "published" else 2)


def test_a_missing_bucket_or_an_endpoint_that_does_not_answer_is_one_line(tiny_root, s3, monkeypatch):
    r = capsprep("tracks", "--split", "val", "--dataroot", tiny_root, "--out", "s3://no-such-bucket/out")
    assert r.returncode != 0 and "Traceback" not in r.stderr
    assert r.stderr.splitlines() == [r.stderr.strip()] and "bucket 'no-such-bucket' does not exist" in r.stderr
    monkeypatch.setenv("AWS_ENDPOINT_URL", f"http://127.0.0.1:{_free_port()}")
    monkeypatch.setenv("AWS_MAX_ATTEMPTS", "1")
    location._filesystem.cache_clear()
    try:
        r = capsprep("tracks", "--split", "val", "--dataroot", tiny_root, "--out", "s3://any/out")
    finally:
        location._filesystem.cache_clear()
    assert r.returncode != 0 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert "endpoint does not answer" in r.stderr
    assert "testing" not in r.stderr  # no credential in what is said


@pytest.mark.slow  # Azurite's start; the fast suite keeps S3's missing bucket and refused credentials
def test_on_azure_a_missing_container_or_a_refused_key_is_one_line_that_never_shows_the_secret(tiny_root, azure,
                                                                                              monkeypatch):
    r = capsprep("tracks", "--split", "val", "--dataroot", tiny_root, "--out", "az://no-such-container/out")
    assert r.returncode != 0 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "does not exist" in r.stderr
    name = f"capsprep-test-{next(_BUCKETS)}"
    location.filesystem(f"az://{name}")[0].mkdir(name)
    wrong = os.environ["AZURE_STORAGE_CONNECTION_STRING"].replace(DEV_KEY, "bm90LXRoZS1zZWNyZXQ=")
    monkeypatch.setenv("AZURE_STORAGE_CONNECTION_STRING", wrong)
    location._filesystem.cache_clear()  # made with the environment it was first asked in
    try:
        r = capsprep("tracks", "--split", "val", "--dataroot", tiny_root, "--out", f"az://{name}/out")
    finally:
        monkeypatch.undo()
        location._filesystem.cache_clear()
    err = r.stderr.strip()
    assert r.returncode != 0 and "Traceback" not in err and len(err.splitlines()) == 1, err
    assert "credentials were refused" in err and "bm90LXRoZS1zZWNyZXQ=" not in err and DEV_KEY not in err, err


def test_credentials_missing_or_refused_are_one_line_that_never_shows_the_secret(tiny_root, bucket, s3, monkeypatch):
    import urllib.request

    def tracks() -> str:
        location._filesystem.cache_clear()  # made with the environment it was first asked in
        try:
            r = capsprep("tracks", "--split", "val", "--dataroot", tiny_root, "--out", f"{bucket}/out")
        finally:
            location._filesystem.cache_clear()
        assert r.returncode != 0 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
        return r.stderr

    with monkeypatch.context() as m:  # none anywhere: environment, profile files, instance metadata
        for k in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_PROFILE"):
            m.delenv(k, raising=False)
        m.setenv("AWS_SHARED_CREDENTIALS_FILE", "/nonexistent")
        m.setenv("AWS_CONFIG_FILE", "/nonexistent")
        m.setenv("AWS_EC2_METADATA_DISABLED", "true")
        assert "no credentials found" in tracks()

    def enforce(count: str) -> None:  # moto checks signatures from the next request on
        urllib.request.urlopen(urllib.request.Request(f"{s3}/moto-api/reset-auth", data=count.encode(),
                                                      headers={"Content-Type": "text/plain"}))

    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "AKIAWRONGWRONGWRONG1")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "not-the-secret-0123456789")
    enforce("0")
    try:
        err = tracks()
    finally:
        enforce("inf")
    assert "access denied" in err and "check the credentials" in err and "not-the-secret" not in err, err


def test_a_store_is_not_published_where_no_repository_is_built_and_says_so_in_one_line(tiny_root, tiny_out):
    """A remote scheme with no Icechunk storage of ours: refused in one line, before any shard."""
    import fsspec

    fs = fsspec.filesystem("memory")  # a remote scheme (in this process: the CLI's too)
    fs.mkdir("/norepo")
    out = "memory://norepo/out"
    for name in ("tracks", "states"):
        fs.put(str(tiny_out / name), f"/norepo/out/{name}", recursive=True)
    fs.pipe_file("/norepo/out/dataset.json", (tiny_out / "dataset.json").read_bytes())
    try:
        r = capsprep("render", "--split", "val", "--dataroot", tiny_root, "--out", out)
        assert r.returncode != 0 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert "Icechunk repository" in r.stderr and "s3://" in r.stderr
        assert not fs.exists("/norepo/out/render")
    finally:
        fs.rm("/norepo", recursive=True)


def _epoch_losses(run: Path) -> list:
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    return [(r["epoch"], r["train_loss"], r["val_ade"], r["val_fde"]) for r in rows]


def _fit_quick(where, run: Path) -> list:
    r = capstrain("fit", "--profile", "quick", "--epochs", "1", "--out", where, "--run-dir", run,
                  "--max-train-samples", "128", "--seed", "0")
    assert r.returncode == 0, r.stderr
    return _epoch_losses(run)


def _preprocess(root, where) -> None:
    for stage in ("tracks", "states", "render"):
        for split in ("train", "train_val"):
            r = capsprep(stage, "--split", split, "--dataroot", root, "--out", where)
            assert r.returncode == 0, r.stderr


@pytest.fixture(scope="module")
def folder_fit(synth_root, tmp_path_factory) -> list:
    """The epoch of the folder run that every bucket's run must equal (one for all the buckets)."""
    folder = tmp_path_factory.mktemp("folder-fit")
    _preprocess(synth_root, folder / "out")
    return _fit_quick(folder / "out", folder / "run")


@pytest.mark.slow  # a fit: 20 s, and the folder's once
def test_the_trainer_streams_a_bucket_and_trains_as_from_the_folder(synth_root, remote, folder_fit, tmp_path):
    out = f"{remote}/out"
    _preprocess(synth_root, out)
    assert _fit_quick(out, tmp_path / "bucket") == folder_fit
    # the run names the versions it read by their snapshots (a commit is a new one), and eval checks them
    from capsprep.train.engine import checkpoint

    read = checkpoint.load(tmp_path / "bucket" / "best.pt")["store_ids"]
    assert read == {role: repository.tip(f"{out}/render/{split}.zarr")
                    for role, split in (("train", "train"), ("val", "train_val"))}


@pytest.mark.slow  # a LocalCluster's start
def test_dask_workers_with_no_folder_in_common_render_to_the_bucket(tiny_root, tiny_out, remote, tmp_path,
                                                                     monkeypatch):
    """The workers get their map cache from the bucket into a folder of their own, never the client's."""
    bucket = remote
    from distributed import LocalCluster

    out = f"{bucket}/out"
    for args in (("tracks", "--split", "train"), ("tracks", "--split", "val"), ("states", "--split", "train"),
                 ("states", "--split", "val")):
        assert capsprep(*args, "--dataroot", tiny_root, "--out", out).returncode == 0
    client_cache, worker_cache = tmp_path / "client", tmp_path / "workers"
    monkeypatch.setenv("CAPSPREP_CACHE", str(client_cache))
    # a cluster as on other hosts: its own scheduler, workers whose local folder is not the client's
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                      env={"CAPSPREP_CACHE": str(worker_cache)}) as cluster:
        r = capsprep("render", "--split", "val", "--dataroot", tiny_root, "--out", out,
                     "--scheduler", cluster.scheduler_address)
    assert r.returncode == 0, r.stderr
    _same_store(tiny_out, out)
    fetched = sorted(p.name for p in worker_cache.rglob("*.json") if p.parent.name == "map_cache")
    built = sorted(p.name for p in client_cache.rglob("*.json") if p.parent.name == "map_cache")
    assert fetched and fetched == built  # each map drawn once, by the client; the workers read the bucket's copy


@pytest.mark.slow  # torchrun: two processes and their imports
def test_torchrun_two_ranks_train_an_epoch_from_the_bucket_into_a_run_dir_there(synth_root, remote, tmp_path):
    bucket = remote
    import subprocess
    import sys

    out = f"{bucket}/out"
    for stage in ("tracks", "states", "render"):
        for split in ("train", "train_val"):
            assert capsprep(stage, "--split", split, "--dataroot", synth_root, "--out", out).returncode == 0
    bin_ = Path(sys.executable).parent
    run = f"{bucket}/runs/ddp"  # each rank mirrors it apart; rank 0 puts the run there
    r = subprocess.run([str(bin_ / "torchrun"), "--nproc-per-node", "2", "--master-port", str(_free_port()),
                        str(bin_ / "capstrain"), "fit", "--out", out, "--run-dir", run, "--epochs", "1",
                        "--batch-size", "8", "--max-train-samples", "48", "--no-augment"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    rec, = (json.loads(x) for x in location.read_text(f"{run}/metrics.jsonl").splitlines())
    assert rec["world_size"] == 2 and rec["train_samples"] == 48 and np.isfinite(rec["train_loss"])


@pytest.mark.slow  # 10-12 s each: the fast suite keeps every stage to a bucket
def test_the_later_stages_and_the_tools_on_a_bucket_give_what_they_give_in_a_folder(tiny_root, tiny_out, bucket,
                                                                                    tmp_path):
    import shutil

    folder, out = shutil.copytree(tiny_out, tmp_path / "folder"), f"{bucket}/out"
    _stages(tiny_root, out)
    for where in (folder, out):
        for args in (("input-representation", "--split", "val", "--resolution", "0.5"),
                     ("trajectory-sets", "--split", "val", "--epsilon", "8"), ("verify", "--split", "val"),
                     ("show", "--split", "val", "--index", "0")):
            r = capsprep(*args, "--dataroot", tiny_root, "--out", where)
            assert r.returncode == 0, (where, args, r.stderr)
            assert args[0] != "verify" or "all outputs are intact" in r.stdout, r.stdout
    (ga, ia, _), (gb, ib, _) = readers.open_raster(folder, "val"), readers.open_raster(out, "val")
    for name in ("raster", "agent_state", "target", "origin", "issue"):
        np.testing.assert_array_equal(ga[name][:], gb[name][:], err_msg=name)
    pd.testing.assert_frame_equal(ia, ib)
    from capsprep.pipeline.store import layout

    np.testing.assert_array_equal(readers.load_set(layout.trajectory_set(folder, 8)),
                                  readers.load_set(layout.trajectory_set(out, 8)))
    png = location.read_bytes(layout.picture(out, "val", 0))
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and png == layout.picture(folder, "val", 0).read_bytes()


@pytest.mark.slow  # 5 s; verify on a folder stays fast
def test_verify_finds_a_damaged_shard_on_the_bucket_in_the_published_version(tiny_root, remote):
    bucket = remote
    out = f"{bucket}/out"
    _stages(tiny_root, out)
    fs, path = location.filesystem(f"{out}/render/val.zarr")
    for obj in fs.find(f"{path}/chunks"):  # the repository's chunk objects (the small ones live in its manifests)
        data = bytearray(fs.cat_file(obj))
        data[len(data) // 2] ^= 0xFF
        fs.pipe_file(obj, bytes(data))
    r = capsprep("verify", "--split", "val", "--dataroot", tiny_root, "--out", out)
    assert r.returncode != 0 and "BAD" in r.stdout and "array layers, shard 0" in r.stdout, r.stdout + r.stderr


@pytest.mark.parametrize("cli_, args", [(capsprep, ["tracks", "--split", "val", "--dataroot", "s3://b/nuscenes"]),
                                        (capstrain, ["tables", "--runs-dir", "s3://b/runs"]),
                                        (capsprep, ["show", "--split", "val", "--png", "s3://b/a.png"])])
def test_an_option_that_takes_a_local_path_refuses_a_url_instead_of_folding_it_into_a_folder(cli_, args, tmp_path,
                                                                                            monkeypatch):
    monkeypatch.chdir(tmp_path)  # click.Path would make s3://b/x the folder ./s3:/b/x
    r = cli_(*args)
    assert r.returncode == 2 and "takes a local path" in r.stderr and "Traceback" not in r.stderr
    assert not any(tmp_path.iterdir())


def test_the_plan_takes_a_folder_only_and_says_so_in_one_line_writing_nothing(tiny_root, bucket, tmp_path,
                                                                            monkeypatch):
    monkeypatch.chdir(tmp_path)  # a URL taken for a path would land here, as a folder named "s3:"
    r = capsprep("plan", "--dataroot", tiny_root, "--out", f"{bucket}/out")
    assert r.returncode != 0 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert "takes --out as a folder only" in r.stderr
    assert not any(tmp_path.iterdir())
    fs, path = location.filesystem(bucket)
    assert fs.ls(path, detail=False, refresh=True) == []




FIT = ("fit", "--model", "states", "--train-split", "train", "--val-split", "val", "--batch-size", "8",
       "--max-train-samples", "32", "--no-augment", "--seed", "0", "--epochs", "3")


@pytest.mark.slow  # four fits, one in its own process: 20 s
def test_a_fit_killed_on_one_host_resumes_from_the_bucket_on_another_and_ends_as_a_folder_run(
        tiny_root, tiny_out, remote, tmp_path, monkeypatch):
    bucket = remote
    import shutil
    import subprocess
    import sys
    import time

    runs, out = f"{bucket}/runs/states", shutil.copytree(tiny_out, tmp_path / "out")
    for args in (("render", "--split", "train"), ("tracks", "--split", "train_val"), ("states", "--split", "train_val"),
                 ("render", "--split", "train_val"), ("baselines", "--split", "train_val")):
        # train to train on, val to select the checkpoint on, train_val to report on
        assert capsprep(*args, "--dataroot", tiny_root, "--out", out).returncode == 0
    folder = tmp_path / "folder"
    assert capstrain(*FIT, "--out", out, "--run-dir", folder).returncode == 0
    # host A: killed (SIGKILL) once the bucket holds its first epoch
    fs, path = location.filesystem(runs)
    fit = subprocess.Popen([sys.executable, "-c", "from capsprep.train.cli import main; main()", *FIT, "--out",
                            str(out), "--run-dir", runs], env={**os.environ, "CAPSPREP_CACHE": str(tmp_path / "a")},
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not fs.exists(f"{path}/last.pt") and fit.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    fit.kill()
    fit.wait()
    done = len(location.read_text(f"{runs}/metrics.jsonl").splitlines())
    assert 1 <= done < 3, fit.stderr.read()
    names = {k[len(path) + 1:] for k in fs.find(path)}
    assert {"best.pt", "last.pt", "metrics.jsonl", "config.json", "splits.json"} <= names, names
    assert not any(n.startswith(".") for n in names)  # no lock, no temporary: only the run's files
    # host B: nothing of the run on its disk
    monkeypatch.setenv("CAPSPREP_CACHE", str(tmp_path / "b"))
    r = capstrain(*FIT, "--out", out, "--run-dir", runs, "--resume")
    assert r.returncode == 0, r.stderr
    rows = [json.loads(x) for x in location.read_text(f"{runs}/metrics.jsonl").splitlines()]
    assert [(r["epoch"], r["train_loss"], r["val_ade"], r["val_fde"]) for r in rows] == _epoch_losses(folder)
    for run in (runs, folder):
        r = capstrain("eval", "--out", out, "--run-dir", run, "--split", "train_val")
        assert r.returncode == 0, r.stderr
    assert json.loads(location.read_text(f"{runs}/results.json")) == json.loads((folder / "results.json").read_text())
    assert location.read_bytes(f"{runs}/ade_fde.png")[:4] == b"\x89PNG"


@pytest.mark.parametrize("mask", [0o022, pytest.param(0o077, marks=pytest.mark.slow)], ids=["022", "077"])
def test_a_bucket_runs_mirror_is_as_readable_as_the_umask_allows(bucket, tmp_path, monkeypatch, mask):
    from capsprep.train.engine.run_dir import synced
    from tests.test_permissions import wrong_modes

    monkeypatch.setenv("CAPSPREP_CACHE", str(tmp_path / "cache"))
    fs, path = location.filesystem(f"{bucket}/runs/r1")
    for name in ("config.json", "metrics.jsonl", "sub/best.pt"):
        fs.pipe_file(f"{path}/{name}", b"{}")
    old = os.umask(mask)
    try:
        with synced(f"{bucket}/runs/r1", push=False, lock="fit") as rd:  # the shared mirror, a writer's
            assert (rd.local / "sub" / "best.pt").is_file()
            assert wrong_modes(tmp_path / "cache", mask) == []
    finally:
        os.umask(old)


def test_an_objects_key_that_climbs_out_of_the_run_is_refused_and_nothing_is_written_outside(bucket, tmp_path,
                                                                                               monkeypatch):
    monkeypatch.setenv("CAPSPREP_CACHE", str(tmp_path / "cache"))
    fs, path = location.filesystem(f"{bucket}/runs/r1")
    fs.pipe_file(f"{path}/config.json", b"{}")
    fs.pipe_file(f"{path}/../../../../../x/ESCAPED.txt", b"planted")  # anyone who can write to the bucket
    if not any(".." in k for k in fs.find(path)):
        pytest.skip("this S3 client normalises '..' in keys itself")
    r = capstrain("summary", "--run-dir", f"{bucket}/runs/r1")
    assert r.returncode != 0 and "is not a plain relative name: refused" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not list(tmp_path.rglob("ESCAPED.txt"))


def test_a_reader_never_deletes_a_running_fits_mirror_and_a_second_fit_stops_at_its_lock(bucket, tmp_path,
                                                                                          monkeypatch):
    from capsprep.pipeline.store.lock import output_lock
    from capsprep.train.engine.run_dir import mirror

    monkeypatch.setenv("CAPSPREP_CACHE", str(tmp_path / "cache"))
    url = f"{bucket}/runs/r2"
    location.filesystem(url)[0].pipe_file(f"{location.filesystem(url)[1]}/config.json", b"{}")
    local = mirror(url)
    with output_lock(local, "fit"):  # a fit running on this host, its epoch not pushed yet
        (local / "last.pt").write_bytes(b"unpushed epoch")
        capstrain("summary", "--run-dir", url)  # a reader on the same URL
        assert (local / "last.pt").read_bytes() == b"unpushed epoch"
        r = capstrain("fit", "--out", tmp_path, "--run-dir", url, "--resume")
        assert r.returncode != 0 and "already running" in r.stderr, r.stderr
        assert (local / "last.pt").read_bytes() == b"unpushed epoch"


def test_a_rank_from_the_environment_must_be_an_integer(monkeypatch):
    from capsprep.train.engine.run_dir import mirror

    monkeypatch.setenv("RANK", "../../x")
    with pytest.raises(CapsprepError, match=r"RANK='../../x' is not an integer"):
        mirror("s3://bucket/runs/r1")


def test_a_reader_keeps_the_version_it_opened_while_another_is_committed(remote):
    """A reader pins the snapshot it opened: the next commit changes what a new reader opens, never what it reads."""
    bucket = remote
    store, index = f"{bucket}/o/render/val.zarr", f"{bucket}/o/render/val.index"
    write = lambda path: location.put_bytes(path, b"index")  # noqa: E731
    for store_id in ("aaa", "bbb"):
        c = commit.RepoCommit(store, index)
        c.up_to_date("h", True)
        c.publish(c.open("h", True, lambda p, sid=store_id: _tiny_store(p, sid)), write)
        if store_id == "aaa":
            pinned = readers.version_of(f"{bucket}/o", "render", "val")
            held = readers.open_at(pinned)
    assert held.attrs["store_id"] == "aaa" and readers.open_at(pinned).attrs["store_id"] == "aaa"
    assert readers.open_at(readers.version_of(f"{bucket}/o", "render", "val")).attrs["store_id"] == "bbb"
    # what a run compares is the snapshot: the one it opened, and main's now
    now = readers.current_version_id(f"{bucket}/o", "val")
    assert readers.version_id(pinned, "aaa") != now == readers.version_id(
        readers.version_of(f"{bucket}/o", "render", "val"), "bbb") == repository.tip(store)
