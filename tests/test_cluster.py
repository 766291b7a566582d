"""The render stage on a Dask cluster: the same store as local workers, whatever happens to a worker."""

from __future__ import annotations

import logging
import os
import shutil
import signal
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from capsprep.pipeline.config import RenderConfig
from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.maps import map_cache
from capsprep.pipeline.stages.render import RenderTask, _write_shard, run_render
from capsprep.pipeline.store.cluster import parse
from capsprep.pipeline.store.commit import LocalPartial

from . import cli

CFG = RenderConfig(shard_samples=16)  # 31 shards of the small val split: a kill lands mid-run


def _files(store: Path) -> dict[str, bytes]:
    """Every chunk and shard file of a store (not zarr.json: its attributes carry the store's uuid)."""
    return {str(p.relative_to(store)): p.read_bytes() for p in sorted(store.rglob("*"))
            if p.is_file() and p.name != "zarr.json"}


def _out(stores: Path, path: Path) -> Path:
    shutil.copytree(stores / "states", path / "states")
    return path


@pytest.mark.slow  # a Dask cluster started and a worker killed: the engine's resume is in make test (render)
def test_a_worker_killed_mid_run_changes_nothing_in_the_store(stores, synth_root, tmp_path):
    from distributed import Client, LocalCluster

    ref = _out(stores, tmp_path / "ref")
    run_render(synth_root, ref, "val", CFG, workers=2, progress=False)
    out = _out(stores, tmp_path / "dask")
    res, errors = {}, []

    def render():
        try:
            res.update(run_render(synth_root, out, "val", CFG, progress=False, scheduler=address))
        except Exception as e:  # noqa: BLE001 - reported by the assertion below
            errors.append(e)

    with LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=None,
                      silence_logs=logging.ERROR) as cluster, Client(cluster) as client:
        address = cluster.scheduler_address
        th = threading.Thread(target=render)
        th.start()
        marks = out / "render" / ".val.zarr.partial" / ".committed"
        deadline = time.time() + 120
        while time.time() < deadline and th.is_alive() and not (marks.is_dir() and len(list(marks.iterdir())) > 3):
            time.sleep(0.01)
        killed = len(list(marks.iterdir())) if marks.is_dir() else None
        os.kill(next(iter(client.run(os.getpid).values())), signal.SIGKILL)  # one worker, mid-task
        th.join(timeout=300)
    assert not errors, errors
    n_shards = -(-res["samples"] // CFG.shard_samples)
    assert res["complete"] and killed is not None and killed < n_shards, killed  # it was killed mid-run
    a, b = ref / "render" / "val.zarr", out / "render" / "val.zarr"
    fa, fb = _files(a), _files(b)
    assert fa.keys() == fb.keys() and all(fa[k] == fb[k] for k in fa)  # byte for byte
    ia = pq.read_table(ref / "render" / "val.index.parquet").to_pandas()
    ib = pq.read_table(out / "render" / "val.index.parquet").to_pandas()
    pd.testing.assert_frame_equal(ia, ib)


@pytest.mark.slow  # 4 s: a render, then a timeout
def test_a_scheduler_that_does_not_answer_is_one_line_and_the_store_stays(stores, synth_root, tmp_path):
    out = _out(stores, tmp_path / "out")
    run_render(synth_root, out, "val", CFG, progress=False)
    before = _files(out / "render" / "val.zarr")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # nobody listens there once closed
    r = cli.capsprep("render", "--split", "val", "--shard-samples", "32", "--overwrite", "--scheduler",
                     f"tcp://127.0.0.1:{port}", "--scheduler-timeout", "1", "--dataroot", synth_root, "--out", out)
    assert r.returncode != 0
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "no Dask scheduler answers at tcp://127.0.0.1" in lines[0], r.stderr
    assert _files(out / "render" / "val.zarr") == before


def test_a_worker_that_cannot_see_the_output_folder_says_so(stores, synth_root, tmp_path):
    data = {"map_name": np.array(["boston-seaport"])}
    missing = LocalPartial(tmp_path / "elsewhere" / ".val.zarr.partial")
    with pytest.raises(CapsprepError, match="cannot see .*shared filesystem"):
        _write_shard(RenderTask(0, 0, data, missing, CFG, synth_root, tmp_path / "elsewhere", None))
    with pytest.raises(CapsprepError, match="map cache .* is missing: the workers must see the output folder"):
        map_cache.open_map_raster(synth_root, tmp_path / "nowhere", "boston-seaport", CFG.drawn, 3.0,
                                  progress=False, build=False)


@pytest.mark.parametrize("bad", ["local:0", "local:x", "host:8786"])
def test_a_malformed_scheduler_is_refused(bad):
    with pytest.raises(CapsprepError, match="--scheduler"):
        parse(bad)


@pytest.mark.slow  # a LocalCluster, each worker loading the devkit
def test_the_devkits_input_representation_on_a_dask_cluster_equals_forked_workers(tiny_root, tiny_out, tmp_path):
    """Its typed task carries what a worker rebuilds the devkit's InputRepresentation from: nothing inherited."""
    from capsprep.pipeline.store import readers

    stores = {}
    for name, how in (("forked", ("--workers", "2")), ("dask", ("--scheduler", "local:2"))):
        out = shutil.copytree(tiny_out, tmp_path / name)
        r = cli.capsprep("input-representation", "--split", "val", "--resolution", "0.5", "--shard-samples", "16",
                         *how, "--dataroot", tiny_root, "--out", out)
        assert r.returncode == 0, r.stderr
        stores[name] = readers.open_raster(out, "val")
    (a, ia, _), (b, ib, _) = stores["forked"], stores["dask"]
    assert int(a.attrs["n"]) > 16  # several shards, so both workers had some
    for name in ("raster", "agent_state", "target", "origin", "issue"):
        np.testing.assert_array_equal(a[name][:], b[name][:], err_msg=name)
    pd.testing.assert_frame_equal(ia, ib)
