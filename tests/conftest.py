"""Fixtures: one embedded dataroot per test session, loaded through the real devkit (never mocked).

The default suite shares a 20-scene dataroot (the 10 mini scenes + 10: ~760 train / 230 train_val /
490 val entries, both maps in every split): every property holds on it at a third of the 60-scene
default's cost. What needs the full size (`make demo`'s dataset) uses `full_root`, behind `slow`.
"""

from __future__ import annotations

import contextlib
import os

import numpy as np
import pyarrow.parquet as pq
import pytest
from hypothesis import settings

from capsprep.pipeline.config import SynthConfig
from capsprep.pipeline.synth import write_dataroot

SMALL = SynthConfig(scenes=20)  # the default suite's dataset

# Property tests draw the same examples on every run (a CI run is not the place to discover a new
# counterexample: a red run must mean a change broke something). HYPOTHESIS_PROFILE=explore draws new
# ones each run, for hunting counterexamples on purpose.
settings.register_profile("ci", derandomize=True)
settings.register_profile("explore", derandomize=False, max_examples=200)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("nuscenes-synth")
    summary = write_dataroot(root, SMALL)
    root.joinpath(".summary").write_text(repr(summary))
    return root


@pytest.fixture(scope="session")
def full_root(tmp_path_factory):
    """The default embedded dataset, as `capsprep synth` writes it (60 scenes): slow tests only."""
    root = tmp_path_factory.mktemp("nuscenes-synth-full")
    write_dataroot(root, SynthConfig())
    return root


# A devkit comparison runs on a seeded sample by default and on the whole split under `slow`:
# parametrize a test with `n` over WHOLE_OR_SAMPLE(k) and pass its rows through `sample_rows`.
def WHOLE_OR_SAMPLE(k: int) -> list:  # noqa: N802 - reads as a constant in the parametrize line
    return [pytest.param(k, id=f"sample{k}"), pytest.param(None, id="whole", marks=pytest.mark.slow)]


def sample_rows(df, n: int | None, by: str | None = "map_name", seed: int = 0):
    """`n` rows of each `by` group (every group is covered), seeded; all rows when n is None."""
    if n is None:
        return df
    groups = [df] if by is None else [g for _, g in df.groupby(by, sort=True)]
    rng = np.random.default_rng(seed)
    keep = np.sort(np.concatenate([rng.choice(g.index.to_numpy(), size=min(n, len(g)), replace=False)
                                   for g in groups]))
    return df.loc[keep]


@pytest.fixture(scope="session")
def nusc(synth_root):
    from nuscenes import NuScenes

    return NuScenes(version="v1.0-trainval", dataroot=str(synth_root), verbose=False)


@pytest.fixture(scope="session")
def helper(nusc):
    from nuscenes.prediction import PredictHelper

    return PredictHelper(nusc)


@pytest.fixture(scope="session")
def maps(synth_root):
    from nuscenes.map_expansion.map_api import NuScenesMap

    return {name: NuScenesMap(str(synth_root), name) for name in ("boston-seaport", "singapore-onenorth")}


def location_of(nusc, sample_token: str) -> str:
    scene = nusc.get("scene", nusc.get("sample", sample_token)["scene_token"])
    return nusc.get("log", scene["log_token"])["location"]


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory):
    """A 3-scene dataroot to copy and break in bad-input tests: on straights (`--no-junctions`), whose cars stay
    near the ego car longer, its one val scene has ~80 entries, three shards of 32 (a junction scene has ~20)."""
    root = tmp_path_factory.mktemp("tiny-synth")
    write_dataroot(root, SynthConfig(scenes=3, junctions=False))
    return root


@pytest.fixture(scope="module")
def tiny_out(tiny_root, tmp_path_factory):
    """Every stage done on the tiny dataroot's val split (train gives the statistics), through the CLI: one
    per test module, which may break copies of it."""
    from tests import cli

    out = tmp_path_factory.mktemp("tiny-out")
    for args in (("tracks", "--split", "train"), ("tracks", "--split", "val"), ("states", "--split", "train"),
                 ("states", "--split", "val"), ("render", "--split", "val"), ("baselines", "--split", "val")):
        r = cli.capsprep(*args, "--dataroot", tiny_root, "--out", out)
        assert r.returncode == 0, r.stderr
    return out


@pytest.fixture(scope="session")
def processed(synth_root, tmp_path_factory):
    """tracks + states of every split of the default embedded dataset."""
    from capsprep.pipeline.config import SPLITS, TracksConfig
    from capsprep.pipeline.stages.states import run_states
    from capsprep.pipeline.stages.tracks import run_tracks

    out = tmp_path_factory.mktemp("processed")
    for split in SPLITS:
        run_tracks(synth_root, "v1.0-trainval", out, split, TracksConfig())
    for split in ("train",) + tuple(s for s in SPLITS if s != "train"):
        run_states(out, split)
    return out


@pytest.fixture(scope="session")
def rendered(processed, synth_root):
    """render of mini_val (small) on top of `processed`: shards of 32 samples, chunks of 8 inside."""
    from capsprep.pipeline.config import RenderConfig
    from capsprep.pipeline.stages.render import run_render

    run_render(synth_root, processed, "mini_val", RenderConfig(shard_samples=32, chunk_samples=8), progress=False)
    return processed


@pytest.fixture(scope="session")
def rastered(rendered, synth_root):
    """The devkit's raster of mini_val (`capsprep input-representation`) at 1 m/px (50x50: quick), shards of 16."""
    from capsprep.pipeline.config import InputRepresentationConfig
    from capsprep.pipeline.stages.input_representation import run_input_representation

    run_input_representation(synth_root, "v1.0-trainval", rendered, "mini_val",
                             InputRepresentationConfig(resolution=1.0, shard_samples=16), workers=2, progress=False)
    return rendered


@pytest.fixture(scope="session")
def stores(processed, synth_root):
    """train / train_val / val rendered (shards of 64) + the devkit baselines on val."""
    from capsprep.pipeline.config import RenderConfig
    from capsprep.pipeline.stages.baselines import run_baselines
    from capsprep.pipeline.stages.render import run_render

    for split in ("train", "train_val", "val"):
        run_render(synth_root, processed, split, RenderConfig(shard_samples=64), workers=2, progress=False)
    run_baselines(synth_root, "v1.0-trainval", processed, "val")
    return processed


@pytest.fixture(scope="session")
def mini_root(tmp_path_factory):
    """A v1.0-mini dataroot as nuScenes ships it: the 10 mini scenes, only mini_train / mini_val entries."""
    root = tmp_path_factory.mktemp("nuscenes-mini")
    write_dataroot(root, SynthConfig(mini=True, scenes=10))
    return root


@pytest.fixture(scope="session")
def mini_stores(mini_root, tmp_path_factory):
    """tracks, states and render of mini_train and mini_val (in that order of nothing: val first)."""
    from capsprep.pipeline.config import RenderConfig, TracksConfig
    from capsprep.pipeline.stages.render import run_render
    from capsprep.pipeline.stages.states import run_states
    from capsprep.pipeline.stages.tracks import run_tracks

    out = tmp_path_factory.mktemp("processed-mini")
    for split in ("mini_val", "mini_train"):
        run_tracks(mini_root, "v1.0-mini", out, split, TracksConfig())
    for split in ("mini_val", "mini_train"):  # val first: the statistics come from mini_train's tracks
        run_states(out, split)
        run_render(mini_root, out, split, RenderConfig(shard_samples=64), progress=False)
    from capsprep.pipeline.stages.baselines import run_baselines

    run_baselines(mini_root, "v1.0-mini", out, "mini_val")
    return out


@pytest.fixture(scope="session")
def devkit_masks(processed, maps):
    """`devkit_masks(n)`: (mini_val's tracks, n of each map or all, and the devkit's get_map_mask of each
    of their past positions [rows][T] -> [4, 60, 60], north-up as our chunks), computed once for every
    test that compares a rasteriser with the devkit (~0.1 s a chunk: the devkit is the slow side)."""

    from capsprep.pipeline.config import RenderConfig

    layers, cache = list(RenderConfig().map_layers), {}

    def get(n: int | None):
        if n not in cache:
            df = sample_rows(pq.read_table(processed / "tracks" / "mini_val.parquet").to_pandas(), n)
            cache[n] = df, [[maps[r.map_name].get_map_mask((float(c[0]), float(c[1]), 20, 20), 0, layers,
                                                          (60, 60))[:, ::-1] for c in np.stack(r.past_xy)]
                            for r in df.itertuples()]
        return cache[n]

    return get


@pytest.fixture(scope="session")
def overfit_16(stores):
    """`overfit_16(name, steps)`: the model trained `steps` Adam steps (lr 2e-3, seed 0) on the first 16
    training samples, with its untrained copy and every step's loss; trained once for all who ask."""
    import copy
    from types import SimpleNamespace

    import torch

    from capsprep.train.config import ModelConfig
    from capsprep.train.data.stream import load_split, with_layers
    from capsprep.train.engine.health import health_batch
    from capsprep.train.models.modes import loss_fn
    from capsprep.train.models.registry import get_model

    cache = {}

    def get(name: str, steps: int):
        if (name, steps) not in cache:
            # the store read as the model's layers (the paper's five), as fit reads it
            data = with_layers(load_split(stores, "train"), ModelConfig().layer_names)
            layers, states, target = health_batch(data, 16)
            torch.manual_seed(0)
            model = get_model(ModelConfig(name=name, maps_of="last"))
            untrained = copy.deepcopy(model)
            opt = torch.optim.Adam(model.parameters(), lr=2e-3)
            losses = []
            for _ in range(steps):
                loss = loss_fn(model(layers, states), target, 1.0, 1.0)
                losses.append(float(loss.detach()))
                opt.zero_grad()
                loss.backward()
                opt.step()
            cache[name, steps] = SimpleNamespace(model=model, untrained=untrained, losses=losses,
                                                 batch=(layers, states, target))
        return cache[name, steps]

    return get


# `make test-fast`: every test that needs no dataroot (the maths of rasters, states, capsules, frames,
# metrics, schemas, augmentation; the CLI's argument checks) is marked `fast` here, so the quick loop
# cannot go stale as tests are added. A test that writes a dataroot itself opts out with `dataset`.
DATAROOTS = {"synth_root", "full_root", "tiny_root", "mini_root"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        if not DATAROOTS & set(getattr(item, "fixturenames", ())) and not item.get_closest_marker("dataset"):
            item.add_marker(pytest.mark.fast)


# A Dask Nanny started in this process (a LocalCluster: `render --scheduler local:N`) sets these in os.environ
# before spawning its workers and never unsets them, so every later subprocess of the suite (a torchrun, a
# killed fit's host) would run on 1 thread while this process runs on all: a run compared across the two then
# differs in the last bits. Each test leaves them as it found them.
_THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MALLOC_TRIM_THRESHOLD_")


@contextlib.contextmanager
def _env_restored(names):
    """Each of these variables as it was on entry again on exit, whoever changed it meanwhile."""
    saved = {k: os.environ.get(k) for k in names}
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@pytest.fixture(autouse=True)
def _restore_thread_limits():
    with _env_restored(_THREAD_VARS):
        yield


# What the tools under test put in the system temp folder (a LocalCluster's dask-scratch-space, torchrun's
# error files, a child's tempfile) goes into this session's basetemp instead, so a passing run leaves
# nothing behind in /tmp: CI shares its disk with the session that ran before it.
@pytest.fixture(scope="session", autouse=True)
def _temp_under_basetemp(tmp_path_factory):
    import tempfile

    with _env_restored(("TMPDIR",)):
        os.environ["TMPDIR"] = str(tmp_path_factory.mktemp("system-tmp"))
        tempfile.tempdir = None  # gettempdir() reads TMPDIR again
        yield
    tempfile.tempdir = None
