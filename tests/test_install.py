"""An install that works outside the repository: the wheel in a fresh venv, used from another folder.

The venv sees the heavy dependencies (torch, the devkit, zarr) through a .pth line to this environment's
site-packages instead of downloading them again, and gets the wheel itself with --no-deps: what is tested
is our package, its data files and its defaults, not pip's resolver.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _run(cmd: list[str], cwd: Path, env: dict | None = None, timeout: int = 600) -> subprocess.CompletedProcess:
    r = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout, env={**os.environ, **(env or {})})
    assert r.returncode == 0, f"{' '.join(map(str, cmd))}\n{r.stdout[-1500:]}\n{r.stderr[-3000:]}"
    return r


@pytest.fixture(scope="module")
def wheel_venv(tmp_path_factory) -> Path:
    """A fresh venv holding only the wheel built from this checkout (+ a path to this env's dependencies)."""
    tmp = tmp_path_factory.mktemp("wheel")
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp / "dist"), str(REPO)], cwd=tmp)
    wheel = next((tmp / "dist").glob("capsprep-*.whl"))
    venv = tmp / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], cwd=tmp)
    site = Path(sysconfig.get_path("purelib", vars={"base": str(venv), "platbase": str(venv)}))
    import torch

    (site / "dependencies.pth").write_text(str(Path(torch.__file__).resolve().parents[1]) + "\n")  # torch, devkit...
    _run([sys.executable, "-m", "pip", "--python", str(venv / "bin" / "python"), "install", "-q", "--no-deps",
          str(wheel)], cwd=tmp)
    return venv


@pytest.mark.slow
def test_the_wheel_installs_one_namespace_and_runs_every_stage_from_another_folder(wheel_venv, tmp_path):
    py, bin_ = wheel_venv / "bin" / "python", wheel_venv / "bin"
    work = tmp_path / "elsewhere"
    work.mkdir()
    # nothing of ours at top level: a user's own train.py / pipeline.py shadow nothing and are shadowed by nothing
    probe = ("import importlib.util, capsprep, capsprep.pipeline, capsprep.train, capsprep.schemas; "
             "print(capsprep.pipeline.__file__); "
             "print([n for n in ('pipeline', 'train', 'schemas') if importlib.util.find_spec(n)])")
    r = _run([str(py), "-c", probe], cwd=work)
    assert "site-packages" in r.stdout.splitlines()[0] and str(REPO) not in r.stdout
    assert r.stdout.splitlines()[1] == "[]"
    for tool in ("capsprep", "capstrain"):
        assert re.fullmatch(rf"{tool}, version \d+\.\d+\.\d+\s*", _run([str(bin_ / tool), "--version"], work).stdout)

    root, out = work / "D", work / "out"
    cap = [str(bin_ / "capsprep")]
    _run([*cap, "synth", str(root), "--scenes", "3"], cwd=work)
    stages = [["tracks", "--split", "train"], ["tracks", "--split", "val"], ["states", "--split", "train"],
              ["states", "--split", "val"], ["render", "--split", "train"], ["render", "--split", "val"],
              ["baselines", "--split", "val"], ["input-representation", "--split", "val", "--resolution", "1.0"],
              ["trajectory-sets", "--split", "train", "--epsilon", "8"], ["verify", "--split", "val"],
              ["show", "--split", "val", "--index", "0"]]
    for stage in stages:
        _run([*cap, *stage, "--dataroot", str(root), "--out", str(out)], cwd=work)
    assert (out / "show").is_dir() and (out / "trajectory_sets" / "epsilon_8.pkl").is_file()
    _run([str(bin_ / "capstrain"), "fit", "--model", "states", "--epochs", "1", "--max-train-samples", "8",
          "--max-val-samples", "8", "--batch-size", "8", "--train-split", "train", "--val-split", "val",
          "--out", str(out), "--run-dir", str(work / "run")], cwd=work)
    assert (work / "run" / "best.pt").is_file()

    readme = (REPO / "README.md").read_text()
    blocks = [re.search(rf"<!-- {m}[^>]*-->\n```python\n(.*?)```", readme, re.S).group(1)
              for m in ("loader-example", "dataset-example")]
    (work / "train.py").write_text("raise SystemExit('the user train.py was imported')\n")
    (work / "use.py").write_text("".join(blocks).replace("range(2)", "range(1)"))
    r = _run([str(py), "use.py"], cwd=work, env={"CAPSPREP_OUT": str(out), "OMP_NUM_THREADS": "1"})
    assert "ADE" in r.stdout and "samples, batch" in r.stdout


@pytest.mark.slow  # 5 s: imports every module; the wheel test is slow too
def test_this_environment_has_no_top_level_pipeline_train_or_schemas(tmp_path):
    # the editable install maps capsprep.pipeline -> pipeline/ (and so on): the folders are not packages of their own
    probe = ("import importlib.util; import capsprep.pipeline.cli, capsprep.train.cli; "
             "print([n for n in ('pipeline', 'train', 'schemas') if importlib.util.find_spec(n)])")
    r = _run([sys.executable, "-c", probe], cwd=tmp_path)
    assert r.stdout.strip() == "[]"
