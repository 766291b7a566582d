"""CoverNet's trajectory sets (greedy set cover of the training futures) and the devkit's agent frame."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from pyquaternion import Quaternion

from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.geometry import to_agent, to_global
from capsprep.pipeline.stages.trajectory_sets import build_sets, coverage, greedy_cover, training_futures
from capsprep.pipeline.store import layout
from capsprep.pipeline.store.readers import load_set

from . import cli


def max_pointwise(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b, axis=-1).max())


def test_agent_frame_is_the_devkits_and_round_trips_exactly():
    from nuscenes.prediction.helper import convert_global_coords_to_local, convert_local_coords_to_global

    rng = np.random.default_rng(0)
    for yaw in (-3.1, -1.2, 0.0, 0.4, np.pi / 2, 2.9):
        origin = rng.normal(size=2) * 100
        glob = origin + np.cumsum(rng.normal(size=(12, 2)), 0)
        rot = Quaternion(axis=[0, 0, 1], angle=yaw).elements
        want = convert_global_coords_to_local(glob, (*origin, 0.0), rot)
        local = to_agent((glob - origin)[None], np.array([yaw]))[0]
        np.testing.assert_allclose(local, want, atol=1e-9)
        np.testing.assert_allclose(to_global(local[None], np.array([yaw]))[0] + origin,
                                   convert_local_coords_to_global(want, (*origin, 0.0), rot), atol=1e-9)
        np.testing.assert_allclose(to_global(local[None], np.array([yaw]))[0], glob - origin, atol=1e-12)
    ahead = to_agent(np.array([[[np.cos(0.7), np.sin(0.7)]]]), np.array([0.7]))[0, 0]
    np.testing.assert_allclose(ahead, [0, 1], atol=1e-12)  # heading along +y


def test_the_torch_frame_equals_numpys():
    import torch

    from capsprep.train.models.devkit_models import to_agent as t_agent
    from capsprep.train.models.devkit_models import to_global as t_global

    rng = np.random.default_rng(1)
    off, yaw = rng.normal(size=(5, 3, 12, 2)), rng.uniform(-np.pi, np.pi, 5)
    local = to_agent(off.reshape(5, 36, 2), yaw).reshape(5, 3, 12, 2)
    got = t_agent(torch.tensor(off), torch.tensor(yaw)).numpy()
    np.testing.assert_allclose(got, local, atol=1e-12)
    np.testing.assert_allclose(t_global(torch.tensor(local), torch.tensor(yaw)).numpy(), off, atol=1e-12)


def test_three_clusters_are_covered_by_three_members():
    rng = np.random.default_rng(0)
    t = np.arange(1, 13)[:, None]
    centres = [t * [0, 1.0], t * [0.5, 2.0], t * [-1.0, 0.5]]
    futures = np.concatenate([c + rng.normal(0, 0.05, (40, 12, 2)) for c in centres])
    members = greedy_cover(futures, 1.0)
    assert len(members) == 3
    assert sorted(m // 40 for m in members) == [0, 1, 2]


def eager_greedy(futures: np.ndarray, eps: float) -> list[int]:
    """The textbook greedy set cover, with the full distance matrix (small N only)."""
    d = np.linalg.norm(futures[:, None] - futures[None], axis=-1).max(-1)
    cover, uncovered, chosen = d <= eps, np.ones(len(futures), bool), []
    while uncovered.any():
        i = int((cover & uncovered).sum(1).argmax())
        uncovered &= ~cover[i]
        chosen.append(i)
    return chosen


def test_the_lazy_greedy_chooses_what_the_eager_one_does():
    rng = np.random.default_rng(2)
    futures = np.cumsum(rng.normal(0, 1, (300, 12, 2)), 1)
    for eps in (2.0, 4.0, 8.0):
        chosen = greedy_cover(futures, eps)
        assert coverage(futures, futures[chosen]).max() <= eps + 1e-6
        assert chosen.tolist() == eager_greedy(futures, eps)


def test_every_training_future_is_within_epsilon_and_smaller_epsilon_needs_more(stores, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "render").symlink_to(stores / "render")
    recs = {r["epsilon"]: r for r in build_sets(out, (8.0, 4.0, 2.0), progress=False)}
    futures, source = training_futures(out)
    assert source["futures"] == len(futures) > 500  # the unflagged training futures (~730 of 20 scenes)
    sizes = []
    for eps in (8.0, 4.0, 2.0):
        members = load_set(layout.trajectory_set(out, eps))
        assert members.shape[1:] == (12, 2) and len(members) == recs[eps]["size"]
        assert coverage(futures, members).max() <= eps + 1e-6
        sizes.append(len(members))
    assert sizes[0] <= sizes[1] <= sizes[2]
    # the published format: a pickled list of [12, 2] lists
    raw = pickle.loads(layout.trajectory_set(out, 2.0).read_bytes())
    assert isinstance(raw, list) and len(raw[0]) == 12 and len(raw[0][0]) == 2
    again = build_sets(out, (2.0,), progress=False)
    assert again[0]["written"] is False  # up to date: kept


@pytest.mark.parametrize("content, why", [
    (pickle.dumps([[[0.0, 1.0]] * 11]), r"shape \[1, 11, 2\]"),
    (pickle.dumps([[[0.0, float("nan")]] * 12]), "non-finite"),
    (pickle.dumps([]), r"shape \[0\]"),
    (b"not a pickle", "not a pickled list"),
])
def test_a_bad_trajectory_set_is_one_clear_error(tmp_path, content, why):
    path = tmp_path / "epsilon_2.pkl"
    path.write_bytes(content)
    with pytest.raises(CapsprepError, match=why):
        load_set(path)


def test_capstrain_refuses_a_bad_trajectory_set_in_one_line(tmp_path):
    path = tmp_path / "bad.pkl"
    path.write_bytes(pickle.dumps([[[0.0, 1.0, 2.0]] * 12]))
    res = cli.capstrain("fit", "--model", "covernet", "--trajectory-set", path, "--run-dir", tmp_path / "run")
    assert res.returncode != 0 and len(res.stderr.strip().splitlines()) == 1
    assert "[K, 12, 2]" in res.stderr and not (tmp_path / "run").exists()
