"""`fit --init-from`: a run starts from another run's weights, exactly the parts asked for, and says so; a source
that does not fit is refused in one line that names what differs."""

from __future__ import annotations

import copy
import dataclasses
import json

import pytest
import torch

from capsprep.pipeline.errors import CapsprepError
from capsprep.train.config import PROFILES, ModelConfig
from capsprep.train.engine import checkpoint
from capsprep.train.engine.fit import fit
from capsprep.train.engine.init_from import STANDARDISATION, apply, open_source
from capsprep.train.models.registry import get_model
from tests import cli
from tests.test_faults import one_line

QUICK = PROFILES["quick"]
TINY = dataclasses.replace(QUICK, epochs=1, batch_size=8, max_train_samples=24, max_val_samples=16,
                           model=dataclasses.replace(QUICK.model, map_dropout=0.0))


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    """A run dir whose best.pt holds a capsule model with weights and statistics of its own (every tensor moved
    off its init): the run others start from. A real fit's is the slow test's below."""
    run = tmp_path_factory.mktemp("init") / "src"
    run.mkdir()
    torch.manual_seed(5)
    model = get_model(TINY.model)
    with torch.no_grad():
        for t in model.state_dict().values():
            if t.is_floating_point():
                t.add_(torch.rand_like(t) + 0.1)
    mean, std = [0.1, 0.2, 0.3, 0.4, 0.5], [1.5, 1.4, 1.3, 1.2, 1.1]
    checkpoint.save(run / "best.pt", {"model": model.state_dict(), "epoch": 2, "config": TINY.to_dict(),
                                      "standardisation": {"mean": mean, "std": std},
                                      "splits": {"train": "train", "val": "train_val"}})
    return run


def _fresh(cfg: ModelConfig, seed: int = 1):
    torch.manual_seed(seed)
    model = get_model(cfg)
    return model, copy.deepcopy(model.state_dict())


def _saved(tmp_path, model, cfg: ModelConfig, name: str = "x.pt"):
    path = tmp_path / name
    checkpoint.save(path, {"model": model.state_dict(), "epoch": 3,
                           "config": dataclasses.replace(TINY, model=cfg).to_dict()})
    return path


@pytest.mark.parametrize("parts", ["all", "encoder"])
def test_init_from_copies_exactly_the_parts_asked_for_and_the_rest_keeps_its_init(source, parts):
    src = checkpoint.load(source / "best.pt")["model"]
    model, init = _fresh(TINY.model)
    rec = apply(open_source(source, parts, keep_standardisation=False), model, TINY.model, False)
    copied = 0
    for k, v in model.state_dict().items():
        from_source = (parts == "all" or k.startswith("encoder.")) and k not in STANDARDISATION
        want = src[k] if from_source else init[k]
        assert torch.equal(v, want), k
        assert from_source or not torch.equal(v, src[k]) or torch.equal(init[k], src[k]), k
        copied += from_source
    assert rec["tensors"] == copied > 0 and rec["parts"] == parts and rec["standardisation"] == "refit"
    if parts == "encoder":  # the LSTM and decoder were not touched
        assert torch.equal(model.state_dict()["lstm.weight_ih_l0"], init["lstm.weight_ih_l0"])


def test_a_kept_standardisation_copies_the_sources_statistics(source):
    src = checkpoint.load(source / "best.pt")
    model, _ = _fresh(TINY.model)
    s = open_source(source, "all", keep_standardisation=True)
    apply(s, model, TINY.model, True)
    for k in ("state_mean", "state_std", "frame_mean", "frame_std"):
        assert torch.equal(model.state_dict()[k], src["model"][k]), k
    assert s.mean.tolist() == pytest.approx(src["standardisation"]["mean"])
    assert s.std.tolist() == pytest.approx(src["standardisation"]["std"])


def test_sources_that_do_not_fit_are_refused_naming_what_differs(source, tmp_path):
    states_cfg = dataclasses.replace(TINY.model, name="states")
    states = _saved(tmp_path, get_model(states_cfg), states_cfg, "states.pt")
    model, _ = _fresh(TINY.model)
    with pytest.raises(CapsprepError, match="it is a 'states' model, this run trains 'capsule'"):
        apply(open_source(states, "all", False), model, TINY.model, False)
    with pytest.raises(CapsprepError, match="has no encoder"):  # a states model has no map encoder to copy
        apply(open_source(states, "encoder", False), model, TINY.model, False)
    with pytest.raises(CapsprepError, match="--model states has no map encoder"):
        apply(open_source(source, "encoder", False), get_model(states_cfg), states_cfg, False)
    seven = dataclasses.replace(TINY.model, layer_names=(*TINY.model.layer_names[:-1], "ped_crossing", "stop_line",
                                                         "agent"))
    with pytest.raises(CapsprepError, match="read the layers road_segment,.*,agent; this run's store holds "
                                            "road_segment,.*ped_crossing,stop_line,agent"):
        apply(open_source(source, "encoder", False), get_model(seven), seven, False)
    wide = dataclasses.replace(TINY.model, modes=3)
    with pytest.raises(CapsprepError, match=r"other shapes: decoder.weight is \[24, 128\] there and \[75, 128\]"):
        apply(open_source(source, "all", False), get_model(wide), wide, False)
    with pytest.raises(CapsprepError, match="no checkpoint there"):
        open_source(tmp_path / "nothing", "all", False)


@pytest.mark.slow  # a fit, a summary and an eval over the split (~15 s); the parts above are the fast proof
def test_a_fine_tuned_run_records_its_source_and_starts_from_it(stores, tmp_path):
    """Kept statistics: the run's splits.json writes them out and eval standardises with them."""
    source = tmp_path / "src"
    fit(stores, source, TINY, progress=False)
    run = tmp_path / "ft"
    r = cli.capstrain("fit", "--profile", "quick", "--out", stores, "--run-dir", run, "--epochs", "1",
                      "--batch-size", "8", "--max-train-samples", "24", "--max-val-samples", "16",
                      "--map-dropout", "0", "--init-from", source, "--keep-standardisation")
    assert r.returncode == 0, r.stderr
    assert f"epoch   0 (initialised from {source / 'best.pt'})" in r.stdout
    ck = checkpoint.load(run / "last.pt")
    assert ck["init_from"]["path"] == str((source / "best.pt").resolve())
    assert ck["init_from"]["standardisation"] == "kept" and ck["init_from"]["trained_on"]["train"] == "train"
    assert json.loads((run / "config.json").read_text())["keep_standardisation"] is True
    stats = json.loads((run / "splits.json").read_text())["stats"]
    assert stats["kept_from"] == ck["init_from"]["path"] and len(stats["mean"]) == 5
    summary = cli.capstrain("summary", "--run-dir", run)
    assert summary.returncode == 0 and "initialised from " + str((source / "best.pt").resolve()) in summary.stdout
    assert "all (" in summary.stdout and "standardisation kept" in summary.stdout
    assert cli.capstrain("eval", "--out", stores, "--run-dir", run).returncode == 0


def test_init_options_without_init_from_are_one_line(stores, tmp_path):
    r = cli.capstrain("fit", "--profile", "quick", "--out", stores, "--run-dir", tmp_path / "r",
                      "--init-parts", "encoder")
    assert r.returncode != 0 and "pass --init-from" in one_line(r)
    r = cli.capstrain("fit", "--profile", "quick", "--out", stores, "--run-dir", tmp_path / "r",
                      "--init-from", tmp_path / "none")
    assert r.returncode != 0 and "no checkpoint there" in one_line(r)
