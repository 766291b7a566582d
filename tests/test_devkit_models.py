"""Table II's MTP and CoverNet: the devkit's own networks and losses behind our interface, on its raster."""

from __future__ import annotations

import io
import json
import pickle

import numpy as np
import pytest
import torch

from capsprep.train.config import ModelConfig
from capsprep.train.data.stream import ShardStream, load_split, loader
from capsprep.train.engine.epoch import batch_loss
from capsprep.train.engine.inference import predict_modes
from capsprep.train.models.devkit_models import to_agent
from capsprep.train.models.registry import get_model, parameter_counts

# Checked with torch 2.14.1 / torchvision 0.29.1 (issue 11): the devkit classes on ResNetBackbone('resnet50').
COUNTS = {("mtp", 1): 32_015_449, ("covernet", 64): 32_175_232, ("covernet", 415): 33_613_279,
          ("covernet", 2206): 40_951_006}


def model_of(name: str, modes: int, seed: int = 0):
    torch.manual_seed(seed)
    model = get_model(ModelConfig(name=name, modes=modes))
    if name == "covernet":
        t = torch.arange(1, 13, dtype=torch.float32)[:, None]
        model.set_trajectory_set(torch.stack([t * torch.tensor([0.3 * (k % 7 - 3), 0.5 + 0.1 * k])
                                              for k in range(modes)]))
    return model


def batch(n: int = 4, size: int = 50, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    images = torch.rand(n, 3, size, size, generator=g)
    states = torch.cat([torch.rand(n, 3, generator=g) * 5, (torch.rand(n, 1, generator=g) - 0.5) * 6], 1)
    target = torch.cumsum(torch.rand(n, 12, 2, generator=g), 1)
    return images, states, target


@pytest.mark.parametrize("name, modes", list(COUNTS))
def test_parameter_counts_are_the_devkits(name, modes):
    counts = parameter_counts(model_of(name, modes))
    assert counts["total"] == COUNTS[(name, modes)]
    assert counts["backbone"] == 23_508_032  # torchvision's ResNet-50 without its fc


@pytest.mark.parametrize("name, modes", [("mtp", 1), ("mtp", 3), ("covernet", 40)])
def test_every_input_moves_the_prediction(name, modes):
    model = model_of(name, modes).eval()
    images, states, _ = batch()
    with torch.no_grad():
        trajs, logits = model.forward_modes(images, states)
        assert trajs.shape == (4, modes, 12, 2) and logits.shape == (4, modes)
        base = trajs if name == "mtp" else torch.softmax(logits, 1)  # CoverNet moves its probabilities
        for altered in ((torch.zeros_like(images), states),
                        (images, torch.cat([torch.zeros_like(states[:, :3]), states[:, 3:]], 1))):
            t, lg = model.forward_modes(*altered)
            moved = t if name == "mtp" else torch.softmax(lg, 1)
            assert (moved - base).abs().max() > 1e-6


@pytest.mark.parametrize("name, modes", [("mtp", 1), ("covernet", 40)])
def test_the_yaw_turns_the_agent_frame_prediction_into_global_axes(name, modes):
    """The same image and state vector at another heading: the same trajectories, turned by the heading change."""
    model = model_of(name, modes).eval()
    images, states, _ = batch()
    turned = states.clone()
    turned[:, 3] += 0.9
    with torch.no_grad():
        a, b = model.forward_modes(images, states)[0], model.forward_modes(images, turned)[0]
    c, s = np.cos(0.9), np.sin(0.9)
    rot = torch.tensor([[c, -s], [s, c]], dtype=a.dtype)
    torch.testing.assert_close(b, a @ rot.T, atol=1e-4, rtol=1e-4)


def test_nan_states_are_fed_as_zero():
    model = model_of("mtp", 1).eval()
    images, states, _ = batch()
    nan = states.clone()
    nan[:, :3] = float("nan")
    zero = torch.cat([torch.zeros_like(states[:, :3]), states[:, 3:]], 1)
    with torch.no_grad():
        torch.testing.assert_close(model(images, nan), model(images, zero))


@pytest.mark.parametrize("name, modes", [("mtp", 1), ("covernet", 40)])
def test_gradients_reach_every_block(name, modes):
    from capsprep.train.engine.health import blocks

    model = model_of(name, modes).train()
    images, states, target = batch()
    loss = batch_loss(model, images, states, target, cfg=None)
    loss.backward()
    grads = {k: sum(float(g.norm()) for g in v if g is not None) for k, v in blocks(model).items()}
    assert set(grads) == {"backbone", "head"} and all(v > 0 for v in grads.values()), grads


def test_the_losses_are_the_devkits_on_agent_frame_targets():
    from nuscenes.prediction.models.covernet import ConstantLatticeLoss
    from nuscenes.prediction.models.mtp import MTPLoss

    images, states, target = batch()
    local = to_agent(target, states[:, 3])[:, None]
    cov = model_of("covernet", 40).train()
    torch.manual_seed(1)
    got = cov.training_loss(images, states, target)
    torch.manual_seed(1)
    want = ConstantLatticeLoss(cov.lattice)(cov.net(images, states[:, :3]), local)
    torch.testing.assert_close(got, want)
    mtp = model_of("mtp", 1).train()
    torch.manual_seed(1)
    got = mtp.training_loss(images, states, target)
    torch.manual_seed(1)
    torch.testing.assert_close(got, MTPLoss(1)(mtp.net(images, states[:, :3]), local))


def test_covernets_trajectory_set_travels_in_its_checkpoint():
    model = model_of("covernet", 40)
    buf = io.BytesIO()
    torch.save(model.state_dict(), buf)
    fresh = get_model(ModelConfig(name="covernet", modes=40))
    assert fresh.lattice.abs().sum() == 0
    fresh.load_state_dict(torch.load(io.BytesIO(buf.getvalue())))
    torch.testing.assert_close(fresh.lattice, model.lattice)


def test_predictions_keep_the_25_most_likely_modes_and_min_ade_sees_all(rastered):
    data = load_split(rastered, "mini_val", source="raster")
    model = model_of("covernet", 40)
    stream = ShardStream(data, buffer=0, shuffle=False, rows=data.rows[:20])
    rows, trajs, probs, best = predict_modes(model, stream, 8, min_ade=True)
    assert np.array_equal(rows, data.rows[:20])
    assert trajs.shape == (20, 25, 12, 2) and probs.shape == (20, 25)
    assert (np.diff(probs, axis=1) <= 1e-7).all() and (probs.sum(1) <= 1 + 1e-6).all()  # most likely first
    y = next(iter(loader(stream, 20)))[3]
    top25 = np.linalg.norm(trajs - y.numpy()[:, None], axis=-1).mean(-1).min(1)
    assert (best <= top25 + 1e-5).all() and (best < top25 - 1e-3).any()


def test_the_raster_split_has_the_render_splits_rows_and_identity(rastered):
    render, raster = load_split(rastered, "mini_val"), load_split(rastered, "mini_val", source="raster")
    assert raster.attrs["store_id"] == render.attrs["store_id"]  # baselines are checked against it
    assert np.array_equal(raster.rows, render.rows)
    with pytest.raises(Exception, match="--no-augment"):
        ShardStream(raster, augment=True)
    _, images, states, target = next(iter(loader(ShardStream(raster, shuffle=False, buffer=0), 4)))
    assert images.shape == (4, 3, 50, 50) and images.dtype == torch.uint8 and states.shape == (4, 4)


@pytest.mark.slow
@pytest.mark.parametrize("name, modes", [("mtp", 1), ("covernet", 33)])
def test_each_model_overfits_16_samples(rastered, name, modes):
    data = load_split(rastered, "mini_val", source="raster")
    _, images, states, target = next(iter(loader(ShardStream(data, shuffle=False, rows=data.rows[:16]), 16)))
    model = model_of(name, modes)
    if name == "covernet":  # a set that holds the 16 futures, as a set built from them would
        t = to_agent(target, states[:, 3])
        model.set_trajectory_set(torch.cat([t, t[:1].repeat(modes - 16, 1, 1) + 5.0]))
    # CoverNet at the lr its table rows use; its head ends in a ReLU (the devkit's), so a logit pushed
    # below 0 stays there and its cross-entropy has a floor (measured in 60 steps: 3.59 -> 1.31 at 100 px,
    # flat from step 30; -> 2.19 at this 50 px raster): it must lose 30 %, where MTP's regression loses 90 %
    lr, share = (1e-4, 0.7) if name == "covernet" else (1e-3, 0.1)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    model.train()
    first = None
    for _ in range(60):
        loss = batch_loss(model, images.float() / 255, states, target, cfg=None)
        first = first if first is not None else float(loss.detach())
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss.detach()) <= share * first


@pytest.mark.slow  # a whole CoverNet fit; its loss, modes and checkpoint format are tested in make test
def test_fit_trains_covernet_on_the_raster_and_its_checkpoint_predicts(rastered, tmp_path):
    import dataclasses

    from capsprep.pipeline.stages.trajectory_sets import build_sets
    from capsprep.pipeline.store import layout
    from capsprep.train.config import TrainConfig
    from capsprep.train.engine.checkpoint import load_model
    from capsprep.train.engine.fit import fit

    out = tmp_path / "out"
    out.mkdir()
    for sub in ("render", "raster", "states", "tracks", "dataset.json"):
        if (rastered / sub).exists():
            (out / sub).symlink_to(rastered / sub)
    build_sets(out, (4.0,), split="mini_val", progress=False)
    members = np.asarray(pickle.loads(layout.trajectory_set(out, 4.0).read_bytes()))
    model = ModelConfig(name="covernet", trajectory_set=str(layout.trajectory_set(out, 4.0)), epsilon=4.0,
                        modes=len(members))
    cfg = TrainConfig(epochs=1, batch_size=8, train_split="mini_val", val_split="holdout", max_train_samples=24,
                      max_val_samples=16, model=model)
    with pytest.raises(Exception, match="--no-augment"):
        fit(out, tmp_path / "aug", dataclasses.replace(cfg, augment=True), progress=False)
    res = fit(out, tmp_path / "run", cfg, progress=False)
    assert np.isfinite(res["best_ade6"])
    loaded, _ = load_model(tmp_path / "run" / "best.pt")
    np.testing.assert_allclose(loaded.lattice.numpy(), members, atol=1e-6)  # the set travels in the checkpoint
    health = json.loads((tmp_path / "run" / "health.json").read_text())
    assert health["epoch_1"]["grad_norm"]["backbone"] > 0
