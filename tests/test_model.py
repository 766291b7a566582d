"""The Capsule Network of the paper: exact parameter counts, shapes, squash and routing invariants,
and a map path that carries signal (the map must be able to change the prediction)."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from capsprep.train.config import ROUTINGS, ModelConfig
from capsprep.train.models.capsules import route, squash
from capsprep.train.models.predictors import CapsulePredictor, PrimaryCapsules, UnfusedPrimaryCapsules
from capsprep.train.models.registry import get_model, parameter_counts


def test_parameter_counts_are_exactly_the_papers():
    counts = parameter_counts(CapsulePredictor())
    assert counts == {"backbone": 953_664, "encoder": 953_664, "total": 1_155_160}


def test_resnet50_is_torchvisions_with_the_five_layers_as_input_channels_and_a_linear_to_128():
    from torchvision.models import resnet50

    model = get_model(ModelConfig(name="resnet50"))
    reference = resnet50(weights=None)
    no_fc = sum(p.numel() for n, p in reference.named_parameters() if not n.startswith("fc."))
    assert no_fc == 23_508_032  # torchvision's ResNet-50 without its classifier: the paper's 23.5 M
    # conv1 takes 5 channels instead of 3 (+2 x 64 x 7 x 7); then Linear(2048 -> 128); the same LSTM
    # (map code + state features in) and decoder as the capsule model.
    assert parameter_counts(model) == {"backbone": 23_508_032 + 6_272, "encoder": 23_514_304 + 262_272,
                                       "total": 23_776_576 + 1_155_160 - 953_664}
    assert model.encoder.backbone.conv1.in_channels == 5
    out = model(torch.rand(2, 5, 5, 64, 64), torch.randn(2, 5, 5))
    assert out.shape == (2, 12, 2) and torch.isfinite(out).all()


def test_a_missing_torchvision_is_one_clear_error(monkeypatch):
    import sys

    from capsprep.pipeline.errors import CapsprepError

    monkeypatch.setitem(sys.modules, "torchvision.models", None)  # `import` then raises ImportError
    with pytest.raises(CapsprepError, match="needs torchvision.*torchvision==0.29.1"):
        get_model(ModelConfig(name="resnet50"))


@pytest.mark.parametrize("routing", ROUTINGS)
def test_parameter_counts_do_not_depend_on_the_routing(routing):
    assert parameter_counts(CapsulePredictor(ModelConfig(routing=routing)))["total"] == 1_155_160


def test_states_only_model_is_the_same_network_without_the_map_encoder():
    # Linear(5->128) 768 + LSTM(128->128) 132,096 + Linear(128->24) 3,096
    model = get_model(ModelConfig(name="states"))
    assert parameter_counts(model) == {"backbone": 0, "encoder": 0, "total": 135_960}
    layers, states = torch.rand(2, 5, 5, 64, 64), torch.randn(2, 5, 5)
    assert torch.equal(model(layers, states), model(torch.zeros_like(layers), states))


def test_output_is_twelve_future_offsets_for_both_variants():
    torch.manual_seed(0)
    layers, states = torch.rand(2, 5, 5, 64, 64), torch.randn(2, 5, 5)
    for maps_of in ("all", "last"):
        out = CapsulePredictor(ModelConfig(maps_of=maps_of))(layers, states)
        assert out.shape == (2, 12, 2) and torch.isfinite(out).all()


@pytest.mark.parametrize("name", ["capsule", "states"])
def test_the_cv_prior_adds_constant_velocity_of_the_raw_last_state_and_no_parameters(name):
    cfg = ModelConfig(name=name, prior="cv", maps_of="last")
    model = get_model(cfg)
    assert parameter_counts(model)["total"] == parameter_counts(get_model(ModelConfig(name=name)))["total"]
    mean, std = torch.tensor([1.0, -2.0, 0.0, 0.0, 0.5]), torch.tensor([3.0, 2.0, 1.0, 1.0, 1.0])
    model.set_standardisation(mean, std)
    torch.nn.init.zeros_(model.decoder.weight)
    torch.nn.init.zeros_(model.decoder.bias)
    raw = torch.tensor([[4.0, 2.0, 0.0, 0.0, 0.0]]).repeat(5, 1)[None]  # 4 m/s east, 2 m/s north
    out = model(torch.rand(1, 5, 5, 64, 64), (raw - mean) / std)
    t = torch.arange(1, 13) / 2.0
    torch.testing.assert_close(out[0], torch.stack([4.0 * t, 2.0 * t], dim=1))
    assert "state_mean" in model.state_dict()  # travels with the checkpoint


def test_fused_primary_capsules_equal_the_four_stacks_and_load_their_checkpoints():
    torch.manual_seed(0)
    ref = UnfusedPrimaryCapsules()
    fused = PrimaryCapsules()
    assert sum(p.numel() for p in ref.parameters()) == sum(p.numel() for p in fused.parameters())
    fused.load_state_dict(ref.state_dict())  # an older checkpoint's keys
    x = torch.rand(6, 1, 64, 64)
    torch.testing.assert_close(fused(x), ref(x), atol=1e-6, rtol=0)
    # and through a whole model: an old CapsulePredictor state dict loads into the fused one
    model = CapsulePredictor()
    old = {k: v for k, v in model.state_dict().items() if ".lower" not in k}
    for k, stack in enumerate(ref.stacks):
        for i in (0, 1):
            old[f"encoder.primary.stacks.{k}.{i}.weight"] = stack[i].weight.detach()
            old[f"encoder.primary.stacks.{k}.{i}.bias"] = stack[i].bias.detach()
    old.update({f"encoder.primary.base.0.{w}": getattr(ref.base[0], w).detach() for w in ("weight", "bias")})
    model.load_state_dict(old)
    torch.testing.assert_close(model.encoder.primary(x), ref(x), atol=1e-6, rtol=0)


def test_unknown_model_or_routing_is_refused_by_name():
    with pytest.raises(ValueError, match="model must be one of"):
        get_model(ModelConfig(name="resnet9000"))
    with pytest.raises(ValueError, match="routing must be one of"):
        CapsulePredictor(ModelConfig(routing="softmax"))


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000), st.floats(1e-3, 1e3))
def test_squash_keeps_direction_and_maps_lengths_into_unit_interval(seed, scale):
    v = torch.randn(8, 16, generator=torch.Generator().manual_seed(seed), dtype=torch.float64) * scale
    s = squash(v)
    n = s.norm(dim=-1)
    assert torch.all(n >= 0) and torch.all(n < 1)
    cos = (s * v).sum(-1) / (n * v.norm(dim=-1))
    assert torch.allclose(cos, torch.ones_like(cos))


def test_plain_softmax_couplings_sum_to_one_over_their_axis():
    u_hat = torch.randn(3, 400, 1, 32)
    _, c_in = route(u_hat, 3, "inputs")
    assert torch.allclose(c_in.sum(dim=1), torch.ones(3, 1))
    u_hat = torch.randn(3, 10, 4, 8)
    _, c_out = route(u_hat, 3, "outputs")
    assert torch.allclose(c_out.sum(dim=2), torch.ones(3, 10))


@pytest.mark.parametrize("routing", ["scaled", "maxmin", "outputs"])
def test_uniform_couplings_give_sabours_sum_to_a_single_output(routing):
    u_hat = torch.randn(4, 400, 1, 32, dtype=torch.float64)
    v, c, history = route(u_hat, 1, routing, return_history=True)
    assert torch.allclose(c, torch.ones_like(c))
    assert torch.allclose(v, squash(u_hat.sum(dim=1)))


def _agreeing_inputs(n_agree: int = 300, n_other: int = 100, d: int = 8) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    common = torch.randn(d, generator=g, dtype=torch.float64) * 0.05
    agree = common + 0.002 * torch.randn(n_agree, d, generator=g, dtype=torch.float64)
    other = 0.05 * torch.randn(n_other, d, generator=g, dtype=torch.float64)
    return torch.cat([agree, other])[None, :, None, :]  # [1, I, 1, D]


@pytest.mark.parametrize("routing", ["scaled", "maxmin"])
def test_routing_moves_couplings_to_the_inputs_that_agree(routing):
    u_hat = _agreeing_inputs()
    _, _, history = route(u_hat, 3, routing, return_history=True)
    first, last = history[0][0, :, 0], history[-1][0, :, 0]
    assert torch.allclose(first, torch.ones_like(first))  # the first pass is the plain sum
    assert not torch.allclose(last, first)  # and the later ones route
    assert last[:300].mean() > last[300:].mean()
    if routing == "scaled":
        assert last.sum() == pytest.approx(400)  # the scale of the sum is kept


@pytest.mark.parametrize("routing", ["scaled", "maxmin", "inputs"])
def test_one_routing_iteration_keeps_the_couplings_uniform(routing):
    _, c = route(_agreeing_inputs(), 1, routing)
    assert torch.allclose(c, torch.full_like(c, float(c[0, 0, 0])))


def test_sabours_softmax_over_one_output_never_routes():
    _, _, history = route(_agreeing_inputs(), 3, "outputs", return_history=True)
    assert all(torch.equal(c, torch.ones_like(c)) for c in history)



def test_a_zero_initialised_decoder_with_the_cv_prior_starts_at_constant_velocity_and_still_learns():
    torch.manual_seed(0)
    model = get_model(ModelConfig(maps_of="last", prior="cv", decoder_init="zero"))
    assert parameter_counts(model)["total"] == 1_155_160
    model.set_standardisation(torch.zeros(5), torch.ones(5))
    layers, states = torch.rand(4, 5, 5, 64, 64), torch.randn(4, 5, 5)
    t = torch.arange(1, 13) / 2.0
    torch.testing.assert_close(model(layers, states), states[:, -1, None, :2] * t[None, :, None])
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    for _ in range(2):  # the first step moves only the decoder; from the second on, the map learns
        opt.zero_grad()
        (model(layers, states) - torch.randn(4, 12, 2)).square().mean().backward()
        opt.step()
    assert float(model.encoder.primary.base[0].weight.grad.abs().sum()) > 0


def test_map_dropout_zeroes_the_map_code_of_some_training_samples_and_never_at_evaluation():
    import dataclasses

    torch.manual_seed(0)
    cfg = ModelConfig(maps_of="last", z_norm="batch", map_dropout=0.5)
    model = get_model(cfg)
    plain = get_model(dataclasses.replace(cfg, map_dropout=0.0))
    plain.load_state_dict(model.state_dict())
    layers, states = torch.rand(32, 5, 5, 64, 64), torch.randn(32, 5, 5)
    model.train(), plain.train()
    encoded = []
    model.encoder.register_forward_hook(lambda m, args, out: encoded.append(args[0].shape[0]))
    with torch.no_grad():
        out = model(layers, states)
        blind_model = get_model(dataclasses.replace(cfg, map_dropout=0.0))
        blind_model.load_state_dict(model.state_dict())
        blind_model.train()
        blind_model.map_code = lambda layers, t: torch.zeros(layers.shape[0], t, cfg.hidden)  # every code zeroed
        blind = blind_model(layers, states)
        dropped = (out - blind).abs().amax((1, 2)) < 1e-6
        kept = ~dropped
        ref = plain(layers[kept], states[kept])  # the kept samples alone: their own batch statistics
    assert 8 <= int(dropped.sum()) <= 24  # about half
    assert encoded == [int(kept.sum())]  # the encoder ran on the kept samples only, once
    torch.testing.assert_close(out[kept], ref)
    plain.load_state_dict(model.state_dict())  # the same batch-norm statistics (plain saw other batches)
    model.eval(), plain.eval()
    with torch.no_grad():
        torch.testing.assert_close(model(layers, states), plain(layers, states))
    with pytest.raises(ValueError, match="map_dropout"):
        get_model(dataclasses.replace(cfg, map_dropout=1.0))


def test_map_dropout_that_keeps_no_sample_still_runs_the_encoder_so_that_every_parameter_has_a_gradient():
    import dataclasses

    cfg = ModelConfig(maps_of="all", z_norm="batch", map_dropout=0.5, name="capsule")
    model = get_model(cfg).train()
    layers, states = torch.rand(3, 5, 5, 64, 64), torch.randn(3, 5, 5)
    with torch.no_grad():
        blind_model = get_model(dataclasses.replace(cfg, map_dropout=0.0)).train()
        blind_model.load_state_dict(model.state_dict())
        blind_model.map_code = lambda layers, t: torch.zeros(layers.shape[0], t, cfg.hidden)
        blind = blind_model(layers, states)
    for seed in range(200):  # a draw that drops all 3 (1 in 8)
        torch.manual_seed(seed)
        if not (torch.rand(3) >= 0.5).any():
            break
    torch.manual_seed(seed)
    model.zero_grad()
    out = model(layers, states)
    out.sum().backward()
    torch.testing.assert_close(out, blind)  # every map code zero
    assert all(p.grad is not None for p in model.parameters())


@pytest.mark.parametrize("name", ["capsule", "resnet50", "states", "mtp", "covernet"])
def test_every_registered_model_answers_the_protocol_as_the_registry_declares_it(name):
    # Every model is a Predictor (protocol.py: built at all, it implements every method); the registry reads its
    # class's declarations before it is built (the devkit's only then load the devkit), and the encoder it names
    # is the one whose parameters Table I counts and the encoder's lr scales.
    from capsprep.train.config import MODEL_NAMES
    from capsprep.train.models.protocol import Predictor
    from capsprep.train.models.registry import MODELS, reads_images, store_of

    assert set(MODEL_NAMES) == set(MODELS)
    cfg = ModelConfig(name=name, modes=5 if name == "covernet" else 1)
    model = get_model(cfg)
    assert isinstance(model, Predictor) and type(model) is MODELS[name]
    for what in ("store", "reads_layers", "can_start_at_cv", "uses_trajectory_set"):
        assert getattr(model, what) == getattr(MODELS[name], what), what
    assert store_of(cfg) in ("render", "raster") and reads_images(cfg) == (name != "states")
    enc, blocks = model.map_encoder(), model.grad_blocks()
    assert (enc is not None) == model.reads_layers == (name in ("capsule", "resnet50"))
    counts = parameter_counts(model)
    assert counts["encoder"] == (sum(p.numel() for p in enc.parameters()) if enc is not None else counts["backbone"])
    assert list(blocks) and counts["total"] == sum(p.numel() for p in model.parameters())


def test_a_floor_on_the_codes_batch_std_keeps_a_nearly_constant_code_small():
    """z_norm batch divides by the batch std: a code that hardly varies (per-feature std 1e-3) comes out at
    ~0.3 with BatchNorm's own eps, and at ~0.1 with a floor of 0.01; a code that varies is unchanged by it."""
    torch.manual_seed(0)
    z = 0.5 + 1e-3 * torch.randn(256, 128)
    plain = CapsulePredictor(ModelConfig(z_norm="batch")).train()
    floored = CapsulePredictor(ModelConfig(z_norm="batch", z_floor=0.01)).train()
    assert 0.25 < plain._normalise(z).std(0).mean() < 0.35
    assert 0.08 < floored._normalise(z).std(0).mean() < 0.12
    varied = 0.5 + 0.1 * torch.randn(256, 128)
    assert torch.allclose(floored._normalise(varied), plain._normalise(varied), rtol=0.01, atol=0.01)
