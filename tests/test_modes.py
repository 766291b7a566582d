"""[ours] The multi-modal head: the best mode is picked as the devkit's MTPLoss picks it, only that
mode regresses, the logits learn which one it was, and the submission carries every mode."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from nuscenes.prediction.models.mtp import MTPLoss

from capsprep.train.config import ModelConfig
from capsprep.train.models.modes import best_mode, multimodal_loss
from capsprep.train.models.registry import get_model, parameter_counts

T = torch.arange(1, 13, dtype=torch.float32)


def _line(speed: float, angle_deg: float) -> torch.Tensor:
    a = math.radians(angle_deg)
    return torch.stack([speed * T * math.cos(a), speed * T * math.sin(a)], dim=-1)  # [12, 2]


def _devkit_best(trajs: torch.Tensor, target: torch.Tensor) -> int:
    loss = MTPLoss(trajs.shape[0])
    angles = loss._compute_angles_from_ground_truth(target[None], trajs)
    return loss._compute_best_mode(angles, target[None], trajs)


CASES = {
    "among the modes within the angle, the nearest": (
        [_line(1.0, 0.0), _line(1.2, 3.0), _line(1.0, 20.0)], _line(1.0, 10.0 / 3)),
    "same direction, different speeds: the nearest speed": (
        [_line(0.5, 0), _line(0.9, 0), _line(2.0, 0)], _line(1.0, 0)),
    "a turning mode within the angle at its end": (
        [torch.cat([_line(1.0, 0)[:6], _line(1.0, 0)[5:6] + _line(1.0, 8)[:6]]), _line(1.0, -30)], _line(1.0, 4)),
}


@pytest.mark.parametrize("case", list(CASES))
def test_the_best_mode_is_the_devkits_on_hand_made_trajectories(case):
    modes, target = CASES[case]
    trajs = torch.stack(modes)
    assert int(best_mode(trajs[None], target[None])[0]) == _devkit_best(trajs, target)


def test_the_best_mode_agrees_with_the_devkit_on_random_sets_with_a_mode_near_the_target():
    g = torch.Generator().manual_seed(0)
    for _ in range(50):
        target = torch.cumsum(torch.randn(12, 2, generator=g) + torch.tensor([1.0, 0.0]), 0)
        trajs = torch.cumsum(torch.randn(6, 12, 2, generator=g) * 2, 1)
        trajs[3] = target + 0.05 * torch.randn(12, 2, generator=g)  # at least one within 5 degrees
        assert int(best_mode(trajs[None], target[None])[0]) == _devkit_best(trajs, target)


def test_with_no_mode_within_the_angle_the_nearest_is_taken_not_a_random_one():
    trajs = torch.stack([_line(1.0, 90), _line(1.0, 40), _line(1.0, -120)])
    assert int(best_mode(trajs[None], _line(1.0, 0)[None])[0]) == 1


def test_only_the_best_mode_regresses_and_the_logits_learn_it():
    trajs = torch.stack([_line(1.0, 0), _line(1.0, 45), _line(1.0, 90)])[None].requires_grad_(True)
    logits = torch.zeros(1, 3, requires_grad=True)
    multimodal_loss(trajs, logits, _line(1.1, 44)[None], 1.0, 1.0).backward()
    assert [float(g.abs().sum()) > 0 for g in trajs.grad[0]] == [False, True, False]
    assert int(logits.grad[0].argmin()) == 1  # gradient descent raises the best mode's logit


def test_k_modes_add_only_the_decoders_outputs_and_k_1_is_the_papers_network():
    paper = parameter_counts(get_model(ModelConfig()))["total"]
    assert parameter_counts(get_model(ModelConfig(modes=1)))["total"] == paper == 1_155_160
    five = parameter_counts(get_model(ModelConfig(modes=5)))["total"]
    assert five - paper == 129 * (5 * 24 + 5) - 129 * 24  # Linear(128 -> 5 x 24 + 5 logits)
    torch.manual_seed(0)
    model = get_model(ModelConfig(name="states", modes=5, prior="cv")).eval()
    model.set_standardisation(torch.zeros(5), torch.ones(5))
    states = torch.randn(4, 5, 5)
    trajs, logits = model.forward_modes(None, states)
    assert trajs.shape == (4, 5, 12, 2) and logits.shape == (4, 5)
    most_likely = trajs[torch.arange(4), logits.argmax(1)]
    torch.testing.assert_close(model(None, states), most_likely)


@pytest.mark.slow
@pytest.mark.parametrize("k", [1, 3])
def test_the_devkits_min_ade_1_of_a_k_mode_run_is_its_ade_at_6s(stores, synth_root, tmp_path, k):
    from capsprep.pipeline.devkit.challenge import metrics_table, run_metrics
    from capsprep.train.config import PROFILES
    from capsprep.train.engine.fit import fit
    from capsprep.train.eval.report import evaluate
    from capsprep.train.eval.submission import run_predict

    cfg = dataclasses.replace(PROFILES["quick"], epochs=1, batch_size=8, max_train_samples=32, max_val_samples=16,
                              milestones=(1,),
                              model=ModelConfig(name="states", maps_of="last", prior="cv", modes=k))
    fit(stores, tmp_path / "r", cfg, progress=False)
    ade6 = evaluate(stores, tmp_path / "r")["results"]["states"]["ade"][-1]
    sub = run_predict(stores, tmp_path / "r")["paths"]["states"]
    recs = json.loads(sub.read_text())
    assert {len(r["prediction"]) for r in recs} == {k}
    assert all(abs(sum(r["probabilities"]) - 1) < 1e-9 for r in recs)
    table = dict(metrics_table(run_metrics(synth_root, "v1.0-trainval", sub, "val")["results"]))
    assert table["MinADE_1"] == pytest.approx(ade6, abs=1e-3)
    if k > 1:
        assert table["MinADE_5"] <= table["MinADE_1"] + 1e-9
    assert np.isfinite(table["OffRoadRate"])
