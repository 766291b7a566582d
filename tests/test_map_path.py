"""The map path carries signal: at init and after training, the map layers must move the prediction.

Exact parameter counts and shapes once passed while the map code z was ~1e-16 for every input;
every check here fails on that network (routing "inputs": a plain softmax over 400 inputs).
"""

from __future__ import annotations

import dataclasses

import pytest
import torch

from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.layers import AGENT
from capsprep.train.config import PROFILES, ModelConfig
from capsprep.train.data.stream import load_split, with_layers
from capsprep.train.engine.fit import fit
from capsprep.train.engine.health import blocks, dead_reason, health_batch, map_effect, measure, no_gradient
from capsprep.train.models.predictors import CapsulePredictor
from capsprep.train.models.registry import get_model


@pytest.fixture(scope="module")
def batch(stores):
    """The fit's own health probe size: the spread of z over a batch is measured on it."""
    return health_batch(with_layers(load_split(stores, "train"), ModelConfig().layer_names), 64)  # as fit reads it


@pytest.fixture(scope="module")
def few(batch):
    """16 of those samples: whether a gradient reaches a block, or an input moves the output, needs no more
    (the 5-step models cost 5 encoder passes a sample)."""
    return tuple(t[:16] for t in batch)


def _health(routing: str, batch, maps_of: str = "last", name: str = "capsule") -> dict:
    torch.manual_seed(0)
    model = get_model(ModelConfig(name=name, maps_of=maps_of, routing=routing))
    return measure(model, *batch)


@pytest.mark.parametrize("routing", ["scaled", pytest.param("outputs", marks=pytest.mark.slow),
                                     pytest.param("maxmin", marks=pytest.mark.slow)])
def test_at_init_the_map_code_is_alive_on_real_batches(routing, batch):
    h = _health(routing, batch)
    assert h["z_norm"] > 1e-3
    assert h["z_spread"] > 1e-4  # z differs between samples, i.e. it depends on the map
    assert h["grad_norm"]["primary.base"] > 1e-6  # the first convolution learns
    assert h["map_swap_m"] > 1e-4  # which map it sees matters, not only whether there is one
    assert dead_reason(h) is None


def test_the_plain_softmax_over_inputs_is_caught_as_dead(batch):
    h = _health("inputs", batch)
    assert h["z_norm"] < 1e-3 and h["grad_norm"]["primary.base"] < 1e-6
    assert "does not vary" in dead_reason(h)


# Every step through the encoder (maps_of all) is the costly one: behind slow (the last-step twins check the same
# blocks in make test)
MAP_MODELS = [pytest.param("capsule", "all", marks=pytest.mark.slow), ("capsule", "last"),
              pytest.param("resnet50", "all", marks=pytest.mark.slow),
              ("resnet50", "last")]


@pytest.mark.parametrize("name, maps_of", MAP_MODELS)
def test_gradients_reach_every_block(name, maps_of, few):
    h = _health("scaled", few, maps_of, name)
    assert set(h["grad_norm"]) == set(blocks(get_model(ModelConfig(name=name))))
    assert len(h["grad_norm"]) >= 8  # the encoder's own blocks are listed, not only the LSTM's
    dead = {k: v for k, v in h["grad_norm"].items() if not v > 1e-6}
    assert not dead


@pytest.mark.slow  # 5 s; the health figures are read in fast tests
def test_measuring_health_leaves_batch_norm_statistics_untouched(few):
    torch.manual_seed(0)
    model = get_model(ModelConfig(name="resnet50", z_norm="batch")).train()
    before = {k: v.clone() for k, v in model.named_buffers()}
    measure(model, *few)
    assert all(torch.equal(before[k], v) for k, v in model.named_buffers())  # the val batch teaches nothing


@pytest.mark.parametrize("name", ["capsule", pytest.param("resnet50", marks=pytest.mark.slow)])
def test_each_input_moves_the_prediction(name, few):
    layers, states, _ = few
    torch.manual_seed(0)
    model = get_model(ModelConfig(name=name, maps_of="all")).eval()
    with torch.no_grad():
        p = model(layers, states)
        agent = torch.tensor([float(n == AGENT) for n in model.cfg.layer_names])[:, None, None]
        for name, (l2, s2) in {"map layers": (layers * agent, states),
                               "agent layer": (layers * (1 - agent), states),
                               "past chunks": (torch.cat([torch.zeros_like(layers[:, :-1]), layers[:, -1:]], 1),
                                               states),
                               "states": (layers, torch.zeros_like(states))}.items():
            moved = float((model(l2, s2) - p).norm(dim=-1).mean())
            # untrained, a car's box (~7 x 3 px at the default 40 m window) moves it by ~5e-5 m; a path that
            # carries nothing moves it by exactly 0
            assert moved > 1e-5, f"zeroing the {name} moved the prediction by only {moved:.1e} m"
    assert map_effect(model, layers, states) > 1e-4


def test_fit_refuses_a_dead_map_path_after_the_first_epoch(stores, tmp_path):
    cfg = dataclasses.replace(PROFILES["quick"], epochs=2, batch_size=8, max_train_samples=16, max_val_samples=16,
                              model=ModelConfig(maps_of="last", routing="inputs"))
    with pytest.raises(CapsprepError, match="map path is dead after epoch 1: the map code z does not vary"):
        fit(stores, tmp_path / "dead", cfg, progress=False)
    assert not (tmp_path / "dead" / "last.pt").exists()  # nothing to resume into a dead run
    assert "epoch_1" in (tmp_path / "dead" / "health.json").read_text()


@pytest.mark.slow
def test_after_overfitting_zeroing_the_map_moves_the_prediction(overfit_16):
    run = overfit_16("capsule", 100)  # 100 Adam steps on 16 samples (shared with test_train's overfit check)
    layers, states, _ = run.batch
    before, after = map_effect(run.untrained, layers, states), map_effect(run.model, layers, states)
    # 0.1 m is a third of a pixel at 3 px/m and ~20x the untrained network's effect (a few mm; 4.5 m measured):
    # a network that fits these 16 futures partly through its map code moves them by more than that
    # when the map goes; one whose map path carries nothing moves them by exactly 0.
    assert after > 0.1, (before, after)


def test_batch_normalised_map_code_has_unit_spread_and_no_parameters(batch):
    layers, states, _ = batch
    torch.manual_seed(0)
    plain = CapsulePredictor(ModelConfig(maps_of="last"))
    torch.manual_seed(0)
    normed = CapsulePredictor(ModelConfig(maps_of="last", z_norm="batch"))
    assert sum(p.numel() for p in normed.parameters()) == sum(p.numel() for p in plain.parameters())
    with torch.no_grad():
        z_plain = plain.map_code(layers, 5)[:, -1]
        z = normed.map_code(layers, 5)[:, -1]
    # the paper's z barely differs between samples (~1e-3 per dimension at init); the normalised one
    # differs on the scale of the state features (BatchNorm's eps, 1e-5, damps it below 1 at init)
    assert float(z_plain.std(0).mean()) < 0.01
    assert float(z.std(0).min()) > 10 * float(z_plain.std(0).max())


def test_a_network_no_gradient_reaches_is_called_dead_by_name():
    assert "no gradient reaches any block (backbone 0, head 0)" in no_gradient({"grad_norm": {"backbone": 0.0,
                                                                                          "head": 0.0}})
    assert no_gradient({"grad_norm": {"backbone": 0.0, "head": 1e-9}}) is None
