"""[ours] The agent frame: chunks turned heading-up about the agent, states rotated by the current
yaw, outputs turned back to global axes, so that a rotated world gives a rotated prediction."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from capsprep.train.config import ModelConfig
from capsprep.train.data import augment
from capsprep.train.models.frame import agent_states, heading_up
from capsprep.train.models.registry import get_model

CENTRE = torch.tensor([31.5, 31.5])  # (row, col): the array's centre, so rot90 is exact about it


def _dot(row: float, col: float, n: int = 64) -> torch.Tensor:
    """A smooth blob centred exactly on (row, col): bilinear sampling keeps its centroid."""
    r, c = torch.meshgrid(torch.arange(float(n)), torch.arange(float(n)), indexing="ij")
    return torch.exp(-((r - row) ** 2 + (c - col) ** 2) / (2 * 1.5 ** 2))[None, None, None]


def _centroid(img: torch.Tensor) -> tuple[float, float]:
    w = img[0, 0, 0]
    r, c = torch.meshgrid(torch.arange(64.0), torch.arange(64.0), indexing="ij")
    return float((w * r).sum() / w.sum()), float((w * c).sum() / w.sum())


@pytest.mark.parametrize("psi_deg", [0, 90, 180, -90, 45, 30])
def test_a_point_straight_ahead_of_the_agent_ends_up_straight_above_it(psi_deg):
    psi = math.radians(psi_deg)
    ahead = 12.0  # pixels along the heading; image row 0 is north, so world y is -row
    img = _dot(31.5 - ahead * math.sin(psi), 31.5 + ahead * math.cos(psi))
    r, c = _centroid(heading_up(img, torch.tensor([psi]), CENTRE))
    assert (r, c) == pytest.approx((31.5 - ahead, 31.5), abs=0.05)


def test_states_turn_into_forward_and_left_components():
    # heading north (yaw pi/2) at 5 m/s, accelerating to the west (its left) at 1 m/s^2
    raw = torch.tensor([[[0.0, 5.0, -1.0, 0.0, math.pi / 2 - 0.1], [0.0, 5.0, -1.0, 0.0, math.pi / 2]]])
    feats, psi = agent_states(raw)
    assert float(psi) == pytest.approx(math.pi / 2)
    torch.testing.assert_close(feats[0, -1], torch.tensor([5.0, 0.0, 0.0, 1.0, 0.0]), atol=1e-6, rtol=0)
    assert float(feats[0, 0, 4]) == pytest.approx(-0.1)  # yaw relative to the current one


def _agent_model(name="capsule", prior="cv"):
    torch.manual_seed(0)
    model = get_model(ModelConfig(name=name, maps_of="all", z_norm="none", prior=prior, frame="agent")).eval()
    raw = torch.randn(64, 5, 5) * torch.tensor([5.0, 5.0, 1.0, 1.0, 2.0])
    model.set_standardisation(torch.zeros(5), torch.ones(5), raw_states=raw, centre=CENTRE)
    return model


@pytest.mark.parametrize("name", ["capsule", "states"])
def test_a_world_rotated_by_90_degrees_gives_the_prediction_rotated_by_90_degrees(name):
    model = _agent_model(name)
    rng = np.random.default_rng(0)
    layers = (rng.random((3, 5, 5, 64, 64)) > 0.7).astype(np.float32)
    raw = (rng.normal(size=(3, 5, 5)) * [5, 5, 1, 1, 1]).astype(np.float32)
    target = np.zeros((3, 12, 2), np.float32)
    with torch.no_grad():
        p = model(torch.from_numpy(layers), torch.from_numpy(raw)).numpy()
        for k in (1, 2, 3):
            turned = [augment.apply(k, layers[i], raw[i], target[i]) for i in range(3)]
            lk, sk = (torch.from_numpy(np.stack([t[j] for t in turned])) for j in (0, 1))
            pk = model(lk, sk).numpy()
            expected = np.stack([augment.apply(k, layers[i], raw[i], p[i])[2] for i in range(3)])
            np.testing.assert_allclose(pk, expected, atol=2e-3)
    # ...while the paper's global-frame network is not rotation-equivariant
    torch.manual_seed(0)
    glob = get_model(ModelConfig(name=name, maps_of="all", z_norm="none", prior="cv")).eval()
    glob.set_standardisation(torch.zeros(5), torch.ones(5))
    with torch.no_grad():
        g = glob(torch.from_numpy(layers), torch.from_numpy(raw)).numpy()
        t1 = [augment.apply(1, layers[i], raw[i], target[i]) for i in range(3)]
        g1 = glob(*(torch.from_numpy(np.stack([t[j] for t in t1])) for j in (0, 1))).numpy()
    expected = np.stack([augment.apply(1, layers[i], raw[i], g[i])[2] for i in range(3)])
    assert np.abs(g1 - expected).max() > 0.1


def test_with_a_silent_decoder_the_agent_frame_model_is_exactly_constant_velocity_in_global_axes():
    model = _agent_model("states")
    torch.nn.init.zeros_(model.decoder.weight)
    torch.nn.init.zeros_(model.decoder.bias)
    raw = torch.tensor([[[3.0, -4.0, 0.0, 0.0, -0.9273]] * 5])  # heading along its velocity
    out = model(None, raw)
    t = torch.arange(1, 13) / 2.0
    torch.testing.assert_close(out[0], torch.stack([3.0 * t, -4.0 * t], dim=1), atol=1e-4, rtol=0)


def test_every_input_and_block_of_the_agent_frame_model_matters(stores):
    from capsprep.train.data.stream import load_split, with_layers
    from capsprep.train.engine.health import blocks, health_batch, map_effect, measure

    data = with_layers(load_split(stores, "train"), ModelConfig().layer_names)  # as fit reads it for the model
    layers, states, target = health_batch(data, 16)
    model = _agent_model("capsule").train()
    h = measure(model, layers, states, target)
    assert set(h["grad_norm"]) == set(blocks(model)) and all(v > 1e-6 for v in h["grad_norm"].values())
    assert map_effect(model, layers, states) > 1e-4
    model.eval()
    with torch.no_grad():
        moved = (model(layers, torch.zeros_like(states)) - model(layers, states)).norm(dim=-1).mean()
    assert float(moved) > 1e-3
