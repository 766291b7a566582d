"""Every number a command takes or reads is finite and in range before it is used: one click type for every float
option (walked over every command of both CLIs), and the values read from files checked before anything is
allocated or trained from them."""

from __future__ import annotations

import click
import pytest
import torch

from capsprep.pipeline.cli import cli as capsprep_cli
from capsprep.pipeline.options import FiniteFloat
from capsprep.train.cli import cli as capstrain_cli
from tests import cli


def _float_options():
    for name, group, main in (("capsprep", capsprep_cli, cli.capsprep), ("capstrain", capstrain_cli, cli.capstrain)):
        for cmd_name, cmd in group.commands.items():
            for p in cmd.params:
                if isinstance(p, click.Option) and isinstance(p.type, click.types.FloatParamType):
                    yield pytest.param(main, cmd_name, p, id=f"{name}-{cmd_name}-{p.opts[0]}")


FLOAT_OPTIONS = list(_float_options())


def _numeric_options():
    for name, group in (("capsprep", capsprep_cli), ("capstrain", capstrain_cli)):
        for cmd_name, cmd in group.commands.items():
            for p in cmd.params:
                if isinstance(p, click.Option) and isinstance(p.type, (click.types.FloatParamType,
                                                                       click.types.IntParamType)):
                    yield f"{name} {cmd_name} {p.opts[0]}", p.type


def test_every_numeric_option_of_every_command_has_an_upper_bound():
    """A huge value (1e300, 2^70) is refused by the option's range, never met deep in a stage as an overflow."""
    unbounded = [name for name, t in _numeric_options() if getattr(t, "max", None) is None]
    assert unbounded == []


def test_there_are_float_options_to_walk():
    assert len(FLOAT_OPTIONS) > 10


@pytest.mark.parametrize("main, command, option", FLOAT_OPTIONS)
@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_every_float_option_of_every_command_refuses_nan_and_inf_in_one_line(main, command, option, value, tmp_path):
    assert isinstance(option.type, FiniteFloat), f"{command} {option.opts[0]}: not an options.finite_float"
    r = main(command, f"{option.opts[0]}={value}", "--out" if command != "pretrain-map" else "--crops", tmp_path)
    said = "is not a finite number" in r.stderr or "is not in the range" in r.stderr
    assert r.returncode == 2 and said and len(r.stderr.splitlines()) == 1, r.stderr
    assert not any(tmp_path.iterdir())


@pytest.mark.slow  # a 2-epoch fit
def test_a_non_finite_validation_score_stops_the_run_in_one_line_and_keeps_the_last_good_checkpoint(
        stores, tmp_path, monkeypatch):
    import json

    import numpy as np

    from capsprep.train.engine import checkpoint, fit

    run = tmp_path / "run"
    args = ("fit", "--out", stores, "--run-dir", run, "--epochs", "2", "--max-train-samples", "32",
            "--max-val-samples", "16", "--device", "cpu")
    calls, predict = [], fit.predict

    def diverged(*a, **k):  # the second epoch's validation scores NaN, as weights that blew up would
        rows, pred = predict(*a, **k)
        calls.append(1)
        return rows, pred * np.nan if len(calls) > 2 else pred

    monkeypatch.setattr(fit, "predict", diverged)
    r = cli.capstrain(*args)
    assert r.returncode != 0 and "non-finite validation score after epoch 2" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert checkpoint.load(run / "last.pt")["epoch"] == 1  # epoch 2 saved nothing
    assert [json.loads(x)["epoch"] for x in (run / "metrics.jsonl").read_text().splitlines()] == [1]


@pytest.mark.parametrize("std, says", [([1.0, 0.0, 1.0, 1.0, 1.0], "divide by less than"),
                                       ([1.0, float("nan"), 1.0, 1.0, 1.0], "not finite"),
                                       ([1.0, 1.0, 1.0], "have 5 and 3 values, the inputs 5")])
def test_kept_statistics_that_cannot_standardise_are_refused_in_one_line(tmp_path, std, says):
    from capsprep.pipeline.errors import CapsprepError
    from capsprep.train.engine import checkpoint
    from capsprep.train.engine.init_from import open_source
    from capsprep.train.models.registry import get_model
    from tests.test_init_from import TINY

    path = tmp_path / "best.pt"
    checkpoint.save(path, {"model": get_model(TINY.model).state_dict(), "epoch": 1, "config": TINY.to_dict(),
                           "standardisation": {"mean": [0.0] * 5, "std": std}})
    for keep in (True, False):  # checked when the checkpoint is read, whatever is taken from it
        with pytest.raises(CapsprepError, match=says):
            open_source(path, "all", keep_standardisation=keep)


@pytest.mark.parametrize("change, says", [(lambda ck: ck["model"].update(x=torch.tensor([float("nan")])),
                                           "holds non-finite weights \\(x\\)"),
                                          (lambda ck: ck.update(model=[]), "holds no weights"),
                                          (lambda ck: ck.update(epoch=-3), "has no usable epoch")])
def test_a_checkpoint_is_checked_against_its_schema_before_any_of_it_is_used(tmp_path, change, says):
    from capsprep.train.engine import checkpoint
    from capsprep.train.models.registry import get_model
    from tests.test_init_from import TINY

    ck = {"model": get_model(TINY.model).state_dict(), "epoch": 1, "config": TINY.to_dict()}
    change(ck)
    checkpoint.save(tmp_path / "best.pt", ck)
    with pytest.raises(checkpoint.UnusableCheckpoint, match=says) as e:
        checkpoint.read(tmp_path / "best.pt")
    assert "\n" not in str(e.value)


@pytest.mark.slow  # a crops store made and broken; the limits' check itself is below
def test_a_store_whose_metadata_claims_absurd_sizes_is_refused_before_anything_is_allocated(tiny_root, tmp_path):
    import zarr

    out = tmp_path / "out"
    assert cli.capsprep("crops", "--crops", "40", "--dataroot", tiny_root, "--out", out).returncode == 0
    store = out / "crops" / "map_crops.zarr"
    grp = zarr.open_group(store, mode="r+")
    for name in ("layers", "origin", "map"):  # 40 kB of metadata that says 10^8 crops: 1.86 TiB of layers
        grp[name].resize((10 ** 8, *grp[name].shape[1:]))
    grp.attrs["n"] = 10 ** 8
    r = cli.capstrain("pretrain-map", "--crops", out, "--run-dir", tmp_path / "run", "--device", "cpu")
    assert r.returncode != 0 and "size N = 100000000 is outside the schema crops_store's limit" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not (tmp_path / "run").exists()


def test_sizes_outside_a_schemas_limits_are_named_before_any_array_is_opened():
    from capsprep import schemas
    from capsprep.pipeline.store.readers import size_problems

    doc = schemas.load_doc("crops_store")
    assert size_problems("s", {"N": 40, "L": 5, "P": 64}, doc) == []
    assert size_problems("s", {"N": 10 ** 8, "L": 5, "P": 64}, doc) == [
        "s: size N = 100000000 is outside the schema crops_store's limit 0..200000"]
    assert size_problems("s", {"N": -1, "P": 64}, doc) and size_problems("s", {"P": 10 ** 6}, doc)


def test_a_checkpoint_of_a_model_on_the_devkits_raster_keeps_its_four_raw_inputs(tmp_path):
    from capsprep.train.engine import checkpoint
    from capsprep.train.models.registry import get_model
    from tests.test_init_from import TINY

    ck = {"model": get_model(TINY.model).state_dict(), "epoch": 1, "config": TINY.to_dict(),
          "standardisation": {"mean": [0.0] * 4, "std": [1.0] * 4}}  # MTP / CoverNet: fed raw
    checkpoint.save(tmp_path / "best.pt", ck)
    assert checkpoint.read(tmp_path / "best.pt")["standardisation"]["std"] == [1.0] * 4
