"""Fixtures: one embedded dataroot per test session, loaded through the real devkit (never mocked)."""

from __future__ import annotations

import pytest

from pipeline.config import SynthConfig
from pipeline.synth import write_dataroot


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("nuscenes-synth")
    summary = write_dataroot(root, SynthConfig())
    root.joinpath(".summary").write_text(repr(summary))
    return root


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
    """A 3-scene dataroot to copy and break in bad-input tests."""
    root = tmp_path_factory.mktemp("tiny-synth")
    write_dataroot(root, SynthConfig(scenes=3))
    return root


@pytest.fixture(scope="session")
def processed(synth_root, tmp_path_factory):
    """tracks + states of every split of the default embedded dataset."""
    from pipeline.config import SPLITS, TracksConfig
    from pipeline.states import run_states
    from pipeline.tracks import run_tracks

    out = tmp_path_factory.mktemp("processed")
    for split in SPLITS:
        run_tracks(synth_root, "v1.0-trainval", out, split, TracksConfig())
    for split in ("train",) + tuple(s for s in SPLITS if s != "train"):
        run_states(out, split)
    return out


@pytest.fixture(scope="session")
def rendered(processed, synth_root):
    """render of mini_val (small) on top of `processed`: shards of 32 samples, chunks of 8 inside."""
    from pipeline.config import RenderConfig
    from pipeline.render import run_render

    run_render(synth_root, processed, "mini_val", RenderConfig(shard_samples=32, chunk_samples=8), progress=False)
    return processed


@pytest.fixture(scope="session")
def rastered(rendered, synth_root):
    """The devkit's raster of mini_val (`capsprep raster`) at 1 m/px (50x50: quick), shards of 16."""
    from pipeline.config import RasterConfig
    from pipeline.devkit_raster import run_raster

    run_raster(synth_root, "v1.0-trainval", rendered, "mini_val", RasterConfig(resolution=1.0, shard_samples=16),
               workers=2, progress=False)
    return rendered


@pytest.fixture(scope="session")
def stores(processed, synth_root):
    """train / train_val / val rendered (shards of 64) + the devkit baselines on val."""
    from pipeline.baselines import run_baselines
    from pipeline.config import RenderConfig
    from pipeline.render import run_render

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
    from pipeline.config import RenderConfig, TracksConfig
    from pipeline.render import run_render
    from pipeline.states import run_states
    from pipeline.tracks import run_tracks

    out = tmp_path_factory.mktemp("processed-mini")
    for split in ("mini_val", "mini_train"):
        run_tracks(mini_root, "v1.0-mini", out, split, TracksConfig())
    for split in ("mini_val", "mini_train"):  # val first: the statistics come from mini_train's tracks
        run_states(out, split)
        run_render(mini_root, out, split, RenderConfig(shard_samples=64), progress=False)
    from pipeline.baselines import run_baselines

    run_baselines(mini_root, "v1.0-mini", out, "mini_val")
    return out
