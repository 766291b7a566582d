"""`capstrain tables`: every row its own run, scored on the same samples beside the baselines; a rerun
is a no-op; the cross-map rows never train on the map they are tested on."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

from capsprep.pipeline.config import PAPER_WINDOW, RenderConfig
from capsprep.pipeline.errors import CapsprepError
from capsprep.train.config import PROFILES, window_note
from capsprep.train.data.stream import load_split
from capsprep.train.experiments.tables import TablesConfig, all_rows, row_config, run_tables, worse_than_cv

TINY = TablesConfig(profile="cpu", epochs=1, max_train_samples=64, max_val_samples=16, rows=("capsule_1", "states"))


def test_the_rows_are_table_one_then_cross_map_per_map_then_low_data():
    rows = all_rows(["boston-seaport", "singapore-onenorth"])
    table1 = [r.label for r in rows if r.table == "table1"]
    assert table1[:5] == ["Capsule_1", "Capsule_rho", "ResNet-50_1", "ResNet-50_rho", "States only"]
    cross = [r for r in rows if r.table == "cross_map"]
    assert {(r.train_maps, r.test_maps) for r in cross} == {(("boston-seaport",), ("singapore-onenorth",)),
                                                              (("singapore-onenorth",), ("boston-seaport",))}
    assert all(r.train_fraction == 0.25 for r in rows if r.table == "low_data")
    assert len({r.key for r in rows}) == len(rows)  # one run folder each
    # every row trains under the same profile: only the model, maps and data share differ (and CoverNet's lr)
    ours = [r for r in rows if r.model != "covernet"]
    cfgs = [row_config(r, TablesConfig()) for r in ours]
    assert len({(c.epochs, c.lr, c.batch_size, c.milestones, c.seed) for c in cfgs}) == 1
    paper = next(c for r, c in zip(ours, cfgs) if r.paper_network)
    assert (paper.model.z_norm, paper.model.prior) == ("none", "none")
    assert [r.key for r in rows if r.table == "table2"] == ["mtp_1", "covernet_eps8", "covernet_eps4",
                                                            "covernet_eps2"]
    assert {(r.model, r.modes) for r in rows if r.table == "challenge"} == {("capsule", 5), ("capsule", 10),
                                                                           ("mtp", 5), ("mtp", 10)}


def test_the_tables_profiles_stand_for_the_papers_window_and_fit_says_when_a_store_has_another():
    paper, default = RenderConfig(**PAPER_WINDOW), RenderConfig()
    for name in ("paper", "cpu"):
        assert window_note(PROFILES[name], {"extent_m": paper.extent_m}) is None
        note = window_note(PROFILES[name], {"extent_m": default.extent_m})
        assert f"a {2 * paper.extent_m:g} m window; this store's is {2 * default.extent_m:g} m" in note
        assert all(row_config(r, TablesConfig(profile=name)).window_extent_m == paper.extent_m
                   for r in all_rows(["boston-seaport"]) if r.table == "table1")
    assert window_note(PROFILES["quick"], {"extent_m": paper.extent_m}) is None  # the quick profile takes any


def test_table_two_rows_read_the_raster_unaugmented_and_covernet_takes_its_set(tmp_path):
    from capsprep.pipeline.store import layout

    path = layout.trajectory_set(tmp_path, 4.0)
    path.parent.mkdir(parents=True)
    path.write_bytes(pickle.dumps([[[0.0, float(k + t)] for t in range(12)] for k in range(7)]))
    rows = {r.key: r for r in all_rows(["boston-seaport"])}
    mtp, cov = row_config(rows["mtp_1"], TablesConfig()), row_config(rows["covernet_eps4"], TablesConfig(), tmp_path)
    assert (mtp.model.name, mtp.augment, mtp.model.modes) == ("mtp", False, 1)
    assert (cov.model.name, cov.augment, cov.model.modes, cov.lr) == ("covernet", False, 7, 1e-4)
    assert cov.model.trajectory_set == str(path.resolve()) and cov.model.epsilon == 4.0


@pytest.mark.slow  # every row trained and scored once; the rows, their configs and the markdown are tested in make test
def test_tables_write_both_files_with_the_right_rows_and_a_second_run_is_a_no_op(stores, tmp_path, monkeypatch):
    res = run_tables(stores, tmp_path / "runs", tmp_path / "tables", TINY, progress=False)
    doc = json.loads((tmp_path / "tables" / "table1.json").read_text())
    assert [r["key"] for r in doc["rows"]] == ["capsule_1", "states"]
    md = (tmp_path / "tables" / "table1.md").read_text()
    for name in ("Capsule_1", "States only", "Const. vel. & heading", "Physics oracle", "2.95/7.25"):
        assert name in md  # our rows, the baselines on the same samples, the paper's reference
    n_val = int(load_split(stores, "val").index.map_ok.sum())
    assert {r["n"] for r in doc["rows"]} == {n_val}
    assert doc["rows"][0]["params"]["total"] == 1_155_160 and doc["rows"][0]["epochs"] == 1
    assert (tmp_path / "tables" / "table1.png").stat().st_size > 1000
    assert res["rows"][0]["ade"] != res["rows"][1]["ade"]

    import capsprep.train.experiments.tables
    def no_training(*a, **k):
        raise AssertionError("a finished row was trained again")

    monkeypatch.setattr(capsprep.train.experiments.tables, "fit", no_training)
    before = (tmp_path / "runs" / "capsule_1" / "row.json").stat().st_mtime_ns
    again = run_tables(stores, tmp_path / "runs", tmp_path / "tables", TINY, progress=False)
    assert [r["ade"] for r in again["rows"]] == [r["ade"] for r in res["rows"]]
    assert (tmp_path / "runs" / "capsule_1" / "row.json").stat().st_mtime_ns == before


def test_a_killed_row_resumes_at_its_epoch(stores, tmp_path):
    from capsprep.train.engine.fit import fit

    cfg = TablesConfig(profile="cpu", epochs=2, max_train_samples=32, max_val_samples=16, rows=("states",))
    row = next(r for r in all_rows([]) if r.key == "states")
    fit(stores, tmp_path / "runs" / "states", row_config(row, cfg), progress=False, stop_after=1)  # "killed"
    rec = run_tables(stores, tmp_path / "runs", tmp_path / "tables", cfg, progress=False)["rows"][0]
    lines = (tmp_path / "runs" / "states" / "metrics.jsonl").read_text().splitlines()
    assert rec["epochs"] == 2 and [json.loads(x)["epoch"] for x in lines] == [1, 2]


def test_the_cross_map_rows_train_on_one_map_and_test_on_the_other(stores, tmp_path):
    cfg = TablesConfig(profile="cpu", epochs=1, max_train_samples=32, max_val_samples=16,
                       rows=("cross_boston_seaport_states",))
    rec = run_tables(stores, tmp_path / "runs", tmp_path / "tables", cfg, progress=False)["rows"][0]
    run = tmp_path / "runs" / "cross_boston_seaport_states"
    assert json.loads((run / "splits.json").read_text())["train_maps"] == ["boston-seaport"]
    assert rec["test_maps"] == ["singapore-onenorth"]
    val = load_split(stores, "val")
    assert rec["n"] == int((val.index.map_name.to_numpy()[val.rows] == "singapore-onenorth").sum())
    # the rows it trained and selected on are all Boston's: disjoint by map from the test rows
    from capsprep.train.data.selection import resolve

    _, train, sel, _ = resolve(stores, row_config(next(r for r in all_rows(["boston-seaport", "singapore-onenorth"])
                                                        if r.key == "cross_boston_seaport_states"), cfg))
    for d in (train, sel):
        assert set(d.index.map_name.to_numpy()[d.rows]) == {"boston-seaport"}
    assert "Cross-map" in (tmp_path / "tables" / "cross_map.md").read_text()


def test_an_unknown_row_is_refused_by_name(stores, tmp_path):
    with pytest.raises(CapsprepError, match="unknown row.*nope.*capsule_1"):
        run_tables(stores, tmp_path / "runs", tmp_path / "tables", TablesConfig(rows=("nope",)), progress=False)


def test_worse_than_cv_names_the_horizons():
    cv = {"ade": [1.0] * 6, "fde": [2.0] * 6}
    rec = {"ade": [0.9, 1.1, 0.9, 0.9, 0.9, 0.9], "fde": [1.0] * 5 + [2.5], "baselines": {"const_vel_heading": cv}}
    assert worse_than_cv(rec) == ["ADE@2s", "FDE@6s"]
    assert worse_than_cv({**rec, "ade": list(np.zeros(6)), "fde": list(np.zeros(6))}) == []
