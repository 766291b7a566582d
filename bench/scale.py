"""Benchmark: the engines past one process, each against the one-machine path in the same run.

- render on a 2-worker Dask LocalCluster against `--workers 2` (forked processes);
- `capstrain fit` on 2 processes with gloo (torchrun) against 1 process, one epoch.
"""

from __future__ import annotations

import json
import logging
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from capsprep.pipeline.config import RenderConfig
from capsprep.pipeline.stages.render import run_render

from .record import emit


def _render(dataroot: Path, out: Path, **how) -> tuple[float, int]:
    tmp = Path(tempfile.mkdtemp(prefix="capsprep-scale-"))
    try:
        shutil.copytree(out / "states", tmp / "states")
        if (out / "map_cache").is_dir():
            shutil.copytree(out / "map_cache", tmp / "map_cache")
        t0 = time.perf_counter()
        res = run_render(dataroot, tmp, "train", RenderConfig(), progress=False, **how)
        return time.perf_counter() - t0, res["samples"]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _fit(out: Path, procs: int, samples: int) -> float:
    """Training samples/s of one epoch of the quick profile on `procs` processes."""
    run = Path(tempfile.mkdtemp(prefix="capsprep-fit-"))
    bin_dir = Path(sys.executable).parent
    args = ["fit", "--out", str(out), "--run-dir", str(run / "r"), "--epochs", "1",
            "--max-train-samples", str(samples), "--no-augment"]
    try:
        if procs == 1:
            cmd = [str(bin_dir / "capstrain"), *args]
        else:
            with socket.socket() as s:
                s.bind(("127.0.0.1", 0))
                port = s.getsockname()[1]
            cmd = [str(bin_dir / "torchrun"), "--nproc-per-node", str(procs), "--master-port", str(port),
                   str(bin_dir / "capstrain"), *args]
        subprocess.run(cmd, check=True, capture_output=True, text=True)
        return json.loads((run / "r" / "metrics.jsonl").read_text().splitlines()[0])["train_samples_per_s"]
    finally:
        shutil.rmtree(run, ignore_errors=True)


def run(dataroot: Path, out: Path) -> None:
    from distributed import Client, LocalCluster

    t_local, n = _render(dataroot, out, workers=2)
    t0 = time.perf_counter()
    with LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=None,
                      silence_logs=logging.ERROR) as cluster, Client(cluster):
        start = time.perf_counter() - t0
        t_dask, _ = _render(dataroot, out, scheduler=cluster.scheduler_address)
    emit(f"dask render   train {n} samples | LocalCluster 2 workers {n / t_dask:6.0f} samples/s (+{start:.1f} s to "
          f"start it) | --workers 2 {n / t_local:6.0f} samples/s | ratio {t_local / t_dask:.2f}x")
    one, two = _fit(out, 1, 512), _fit(out, 2, 512)
    emit(f"ddp training  quick profile, 512 samples, 1 epoch | torchrun 2 processes (gloo) {two:5.1f} samples/s | "
          f"1 process {one:5.1f} samples/s | ratio {two / one:.2f}x (2 CPU cores: the same cores either way)")
