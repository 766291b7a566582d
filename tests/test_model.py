"""The Capsule Network of the paper: exact parameter counts, shapes, squash and routing invariants."""

from __future__ import annotations

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from train.capsules import route, squash
from train.model import CapsulePredictor, ModelConfig, parameter_counts


def test_parameter_counts_are_exactly_the_papers():
    counts = parameter_counts(CapsulePredictor())
    assert counts == {"encoder": 953_664, "total": 1_155_160}


def test_output_is_twelve_future_offsets_for_both_variants():
    torch.manual_seed(0)
    layers, states = torch.rand(2, 5, 5, 64, 64), torch.randn(2, 5, 5)
    for maps_of in ("all", "last"):
        out = CapsulePredictor(ModelConfig(maps_of=maps_of))(layers, states)
        assert out.shape == (2, 12, 2) and torch.isfinite(out).all()


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000), st.floats(1e-3, 1e3))
def test_squash_keeps_direction_and_maps_lengths_into_unit_interval(seed, scale):
    v = torch.randn(8, 16, generator=torch.Generator().manual_seed(seed), dtype=torch.float64) * scale
    s = squash(v)
    n = s.norm(dim=-1)
    assert torch.all(n >= 0) and torch.all(n < 1)
    cos = (s * v).sum(-1) / (n * v.norm(dim=-1))
    assert torch.allclose(cos, torch.ones_like(cos))


def test_routing_couplings_sum_to_one_over_the_normalised_axis():
    u_hat = torch.randn(3, 400, 1, 32)
    _, c_in = route(u_hat, 3, "inputs")
    assert torch.allclose(c_in.sum(dim=1), torch.ones(3, 1))
    u_hat = torch.randn(3, 10, 4, 8)
    _, c_out = route(u_hat, 3, "outputs")
    assert torch.allclose(c_out.sum(dim=2), torch.ones(3, 10))
