"""Challenge submissions and the devkit's own metrics: our files are the devkit's format, and its
scores agree with our ADE/FDE where they must."""

from __future__ import annotations

import json

import numpy as np
import pytest
from nuscenes.eval.prediction.data_classes import Prediction

from capsprep.pipeline.devkit.challenge import Scorer, check_submission, metrics_path, metrics_table
from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.store.readers import read_baselines
from capsprep.train.data.stream import load_split
from capsprep.train.engine.inference import targets_of
from capsprep.train.eval.submission import records
from capsprep.train.metrics import ade_fde

from . import cli


@pytest.fixture(scope="module")
def baseline_submission(stores, tmp_path_factory):
    """The constant-velocity baseline's predictions on val's unflagged samples, as a submission."""
    data = load_split(stores, "val")
    pred = read_baselines(stores, "val", data.attrs["store_id"])["const_vel_heading"][data.rows]
    path = tmp_path_factory.mktemp("sub") / "predictions_val_cvh.json"
    path.write_text(json.dumps(records(data.index, data.rows, pred)))
    return path, pred, targets_of(data, data.rows)


@pytest.fixture(scope="module")
def scorer(synth_root):
    """One devkit setup for the module (its OffRoadRate metric rasterises every map: seconds)."""
    return Scorer(synth_root, "v1.0-trainval", "val")


def test_records_round_trip_through_the_devkits_prediction(stores):
    data = load_split(stores, "val")
    rows = data.rows[:5]
    offsets = np.random.default_rng(0).normal(size=(5, 3, 12, 2))
    probs = np.full((5, 3), 1 / 3)
    for rec, row, off in zip(records(data.index, rows, offsets, probs), rows, offsets):
        p = Prediction.deserialize(json.loads(json.dumps(rec)))
        assert p.number_of_modes == 3 and p.prediction.shape == (3, 12, 2)
        origin = data.index.loc[row, ["x", "y"]].to_numpy(float)
        np.testing.assert_allclose(p.prediction - origin, off)  # global frame = origin + offsets
        assert (p.instance, p.sample) == tuple(data.index.loc[row, ["instance_token", "sample_token"]])
    single = records(data.index, rows, offsets[:, 0])[0]
    assert np.asarray(single["prediction"]).shape == (1, 12, 2) and single["probabilities"] == [1.0]


@pytest.mark.slow  # the devkit's compute_metrics over the split, its off-road masks included: 40 s
def test_devkit_min_ade_1_and_min_fde_1_equal_our_ade_and_fde_at_6s(baseline_submission, scorer):
    path, pred, true = baseline_submission
    res = scorer.score(path)
    table = dict(metrics_table(res["results"]))
    ade, fde = ade_fde(pred, true)
    assert table["MinADE_1"] == pytest.approx(ade[-1], abs=1e-6)
    assert table["MinFDE_1"] == pytest.approx(fde[-1], abs=1e-6)
    assert table["MinADE_5"] == table["MinADE_1"]  # one mode: K does not matter
    assert 0.0 <= table["OffRoadRate"] <= 1.0 and 0.0 <= table["MissRate_2_1"] <= 1.0
    assert json.loads(metrics_path(path).read_text()) == json.loads(json.dumps(res["results"]))


def _good(n_modes=1):
    return {"instance": "i", "sample": "s", "prediction": np.zeros((n_modes, 12, 2)).tolist(),
            "probabilities": [1.0 / n_modes] * n_modes}


@pytest.mark.parametrize("change, message", [
    (lambda r: r.update(instance="nope"), "not an entry of this split"),
    (lambda r: r.update(_good(26)), "want [K <= 25, 12, 2]"),
    (lambda r: r.update(prediction=np.zeros((1, 11, 2)).tolist()), "shape (1, 11, 2)"),
    (lambda r: r.update(probabilities=[0.5]), "sum to 1"),
    (lambda r: r.update(probabilities=[0.5, 0.5]), "2 probabilities for 1 modes"),
    (lambda r: r["prediction"][0][3].__setitem__(0, float("nan")), "non-finite"),
    (lambda r: r.pop("sample"), "needs the keys"),
])
def test_a_bad_submission_is_refused_naming_the_record(change, message):
    rec = _good()
    change(rec)
    with pytest.raises(CapsprepError, match=message.replace("[", r"\[").replace("(", r"\(").replace(")", r"\)")):
        check_submission([rec], {("i", "s")}, 12)


def test_a_duplicate_prediction_is_refused():
    with pytest.raises(CapsprepError, match="appears twice"):
        check_submission([_good(), _good()], {("i", "s")}, 12)


def test_capsprep_metrics_on_a_bad_submission_is_one_line_and_writes_nothing(synth_root, tmp_path, monkeypatch):
    import nuscenes.eval.prediction.config as devkit_config

    def no_loading(*a, **k):
        raise AssertionError("the devkit's metrics (and their map rasters) were loaded for a refused file")

    monkeypatch.setattr(devkit_config, "load_prediction_config", no_loading)
    bad = tmp_path / "predictions.json"
    bad.write_text(json.dumps([_good()]))
    r = cli.capsprep("metrics", "--submission", bad, "--split", "val", "--dataroot", synth_root)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "not an entry of this split" in lines[0], r.stderr
    assert not metrics_path(bad).exists()


@pytest.mark.slow  # trains and scores the tables' rows (~45 s): make test stays within its 5 minutes
def test_the_challenge_table_scores_every_row_once_and_cites_its_reference_rows(baseline_submission, synth_root,
                                                                              scorer, tmp_path):
    from capsprep.train.experiments.challenge_table import run_challenge_table

    path, pred, true = baseline_submission
    runs = tmp_path / "runs"
    one, three = runs / "cv_as_a_row", runs / "three_modes"
    for d, key, modes in ((one, "cv_as_a_row", 1), (three, "three_modes", 3)):
        d.mkdir(parents=True)
        (d / "row.json").write_text(json.dumps({"key": key, "label": key, "table": "table2", "split": "val",
                                                "modes": modes}))
    (one / "predictions_val.json").write_text(path.read_text())
    recs = json.loads(path.read_text())
    for r in recs:  # the true future's neighbourhood: the cv mode plus two others, most probable first
        cv = np.asarray(r["prediction"][0])
        r["prediction"] = [cv.tolist(), (cv + 1.0).tolist(), (cv - 1.0).tolist()]
        r["probabilities"] = [0.6, 0.3, 0.1]
    (three / "predictions_val.json").write_text(json.dumps(recs))
    res = run_challenge_table(synth_root, "v1.0-trainval", runs, tmp_path / "tables", "val", progress=False,
                              scorer=scorer)
    rows = {r["key"]: r["metrics"] for r in res["rows"]}
    ade, fde = ade_fde(pred, true)
    assert rows["cv_as_a_row"]["MinADE_1"] == pytest.approx(ade[-1], abs=1e-6)
    assert rows["three_modes"]["MinADE_1"] == pytest.approx(ade[-1], abs=1e-6)  # its most probable is cv
    assert rows["three_modes"]["MinADE_5"] < rows["three_modes"]["MinADE_1"]
    md = (tmp_path / "tables" / "challenge.md").read_text()
    assert "Dulian & Murray, Table II" in md and "| MTP (1 mode) | 3.44 | 8.28 |" in md
    assert "| MHA-JAM | 1.85 | 1.24 | 0.60 | 0.46 |" in md and "not checked against the papers" in md
    assert json.loads((tmp_path / "tables" / "challenge.json").read_text())["leaderboard"][0]["label"] == "CoverNet"
    stamp = metrics_path(one / "predictions_val.json").stat().st_mtime_ns
    run_challenge_table(synth_root, "v1.0-trainval", runs, tmp_path / "tables", "val", progress=False)
    assert metrics_path(one / "predictions_val.json").stat().st_mtime_ns == stamp  # not scored again


def test_the_challenge_table_is_the_trainers_command_and_the_old_one_says_where_it_went(tmp_path):
    res = cli.capstrain("challenge-table", "--split", "val", "--runs-dir", tmp_path / "runs",
                    "--tables-dir", tmp_path / "tables")
    assert res.returncode != 0 and "has no finished table rows on val: run `capstrain tables` first" in res.stderr
    old = cli.capsprep("challenge-table", "--split", "val")
    assert old.returncode != 0 and old.stderr.strip().endswith("run `capstrain challenge-table --split val`")
    assert "Traceback" not in res.stderr + old.stderr and not (tmp_path / "tables").exists()
