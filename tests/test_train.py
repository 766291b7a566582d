"""The trainer: streaming shards, metrics, exact resume, evaluation beside the devkit baselines."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch
import zarr

from capsprep.pipeline.errors import CapsprepError
from capsprep.train.config import PROFILES, ModelConfig
from capsprep.train.data.stream import ShardStream, load_split, loader
from capsprep.train.engine import checkpoint
from capsprep.train.engine.fit import fit
from capsprep.train.metrics import ade_fde

TINY = dataclasses.replace(PROFILES["quick"], epochs=2, batch_size=8, max_train_samples=24, max_val_samples=16,
                           milestones=(1,), model=ModelConfig(maps_of="last"))


@pytest.fixture(scope="module")
def runs(stores, tmp_path_factory):
    """One capsule and one states-only run (1 epoch), shared by the tests that read trained runs."""
    root = tmp_path_factory.mktemp("runs")
    fit(stores, root / "capsule", dataclasses.replace(TINY, epochs=1), progress=False)
    fit(stores, root / "states", dataclasses.replace(TINY, epochs=1, model=ModelConfig(name="states")),
        progress=False)
    return root


def _rows(stream, workers):
    return [int(r) for rows, *_ in loader(stream, 16, workers) for r in rows]


@pytest.mark.parametrize("workers", [0, 1, 2])
def test_stream_yields_each_unflagged_sample_exactly_once_per_epoch(stores, workers):
    data = load_split(stores, "train")
    stream = ShardStream(data, seed=3, buffer=100)
    rows = _rows(stream, workers)
    assert sorted(rows) == data.rows.tolist()
    flagged = set(np.flatnonzero(~data.index.map_ok.to_numpy()))
    assert flagged and not flagged & set(rows)


def test_augmented_stream_keeps_every_sample_once_and_repeats_for_the_same_seed(stores):
    data = load_split(stores, "train_val")
    plain = {int(r): (l, s, y) for r, l, s, y in ShardStream(data, seed=1, augment=False)}
    a = list(ShardStream(data, seed=1, augment=True))
    b = list(ShardStream(data, seed=1, augment=True))
    assert sorted(int(x[0]) for x in a) == sorted(plain)
    assert all(torch.equal(x[2], y[2]) and torch.equal(x[1], y[1]) for x, y in zip(a, b))
    moved = sum(not torch.equal(plain[int(r)][2], y) for r, _, _, y in a)
    assert 0.75 * len(a) < moved < len(a)  # 7 of 8 group elements move the target
    # speeds and future distances are what they were: only directions change
    for r, _, _, y in a[:50]:
        np.testing.assert_allclose(y.norm(dim=-1), plain[int(r)][2].norm(dim=-1), rtol=1e-5, atol=1e-5)


def test_stream_order_changes_per_epoch_and_repeats_for_the_same_seed(stores):
    data = load_split(stores, "train_val")
    a, b = ShardStream(data, seed=1), ShardStream(data, seed=1)
    first = _rows(a, 0)
    a.set_epoch(1)
    assert _rows(b, 0) == first and _rows(a, 0) != first
    assert sorted(_rows(a, 0)) == sorted(first)


def test_stream_standardises_states_with_the_stored_train_statistics(stores):
    data = load_split(stores, "val")
    raw = zarr.open_group(data.path, mode="r")["states"][:]
    row, _, states, _ = next(iter(ShardStream(data, shuffle=False)))
    expected = (raw[row] - np.asarray(data.attrs["stats"]["mean"])) / np.asarray(data.attrs["stats"]["std"])
    np.testing.assert_allclose(states.numpy(), expected, rtol=1e-5, atol=1e-5)


def test_ade_fde_match_a_direct_computation_and_the_devkit_definitions():
    from nuscenes.eval.prediction.metrics import final_distances, mean_distances

    rng = np.random.default_rng(0)
    true = np.cumsum(rng.normal(0, 1, size=(7, 12, 2)), axis=1)
    pred = true + rng.normal(0, 0.5, size=true.shape)
    ade, fde = ade_fde(pred, true)
    d = np.sqrt(((pred - true) ** 2).sum(-1))
    for t in range(1, 7):
        assert ade[t - 1] == pytest.approx(np.mean([d[i, :2 * t].mean() for i in range(7)]))
        assert fde[t - 1] == pytest.approx(d[:, 2 * t - 1].mean())
    assert ade[-1] == pytest.approx(mean_distances(pred[:, None], true[:, None]).mean())
    assert fde[-1] == pytest.approx(final_distances(pred[:, None], true[:, None]).mean())
    line = np.zeros((1, 12, 2))
    off = line + np.array([3.0, 4.0])
    ade, fde = ade_fde(off, line)
    assert np.allclose(ade, 5.0) and np.allclose(fde, 5.0)


@pytest.mark.slow  # the killed-fit proofs (test_faults) resume exactly too; this one in a single process
def test_resume_continues_exactly(stores, tmp_path):
    full = fit(stores, tmp_path / "full", TINY, progress=False)["model"]
    fit(stores, tmp_path / "split", TINY, progress=False, stop_after=1)
    resumed = fit(stores, tmp_path / "split", TINY, resume=True, progress=False)["model"]
    for (k, a), (_, b) in zip(full.state_dict().items(), resumed.state_dict().items()):
        assert torch.equal(a, b), k
    lines = (tmp_path / "split" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["epoch"] for x in lines] == [1, 2]


def test_resume_with_another_config_is_refused(stores, tmp_path):
    fit(stores, tmp_path / "r", dataclasses.replace(TINY, epochs=1), progress=False)
    with pytest.raises(CapsprepError, match="another config"):
        fit(stores, tmp_path / "r", dataclasses.replace(TINY, epochs=1, lr=2 * TINY.lr), resume=True, progress=False)
    with pytest.raises(CapsprepError, match="--resume"):
        fit(stores, tmp_path / "r", dataclasses.replace(TINY, epochs=1), progress=False)


def test_patience_counts_the_epochs_since_the_best_and_zero_never_stops():
    from capsprep.train.engine.fit import patience_spent

    assert not patience_spent(0, 50, 0)
    assert [patience_spent(2, done, best_epoch=3) for done in (3, 4, 5)] == [False, False, True]


def test_with_patience_a_run_that_stops_improving_ends_early_and_its_resume_trains_no_more(stores, tmp_path, capsys):
    # the quick profile's untrained model is constant velocity, epoch 0's candidate; at lr 1e-12 no epoch betters it
    cfg = dataclasses.replace(TINY, epochs=4, lr=1e-12, patience=2, model=PROFILES["quick"].model,
                              check_map_path=False)  # at this lr the map path cannot come alive
    fit(stores, tmp_path / "r", cfg)
    epochs = [json.loads(x)["epoch"] for x in (tmp_path / "r" / "metrics.jsonl").read_text().splitlines()]
    assert epochs == [1, 2] and "stopped early after epoch 2" in capsys.readouterr().out
    assert checkpoint.load(tmp_path / "r" / "best.pt")["epoch"] == 0  # the candidate, never bettered
    fit(stores, tmp_path / "r", cfg, resume=True)
    assert "stopped early after epoch 2" in capsys.readouterr().out
    assert len((tmp_path / "r" / "metrics.jsonl").read_text().splitlines()) == 2


@pytest.mark.slow  # two 4-epoch runs
def test_a_run_with_patience_is_the_run_without_it_cut_where_the_replay_of_its_epochs_says(stores, tmp_path):
    from bench.patience import replay

    cfg = dataclasses.replace(TINY, epochs=4, milestones=(3,), model=PROFILES["quick"].model)
    fit(stores, tmp_path / "all", cfg, progress=False)
    full = (tmp_path / "all" / "metrics.jsonl").read_text().splitlines()
    stop, best = replay([json.loads(x)["val_ade"][-1] for x in full], patience=1)
    fit(stores, tmp_path / "cut", dataclasses.replace(cfg, patience=1), progress=False)
    cut = (tmp_path / "cut" / "metrics.jsonl").read_text().splitlines()
    drop = {"seconds", "train_samples_per_s"}  # the clock's, not the run's
    assert [{k: v for k, v in json.loads(x).items() if k not in drop} for x in cut] == \
        [{k: v for k, v in json.loads(x).items() if k not in drop} for x in full[:stop]]
    assert checkpoint.load(tmp_path / "cut" / "best.pt")["epoch"] == best


def test_evaluation_writes_the_table_and_results_beside_the_baselines(stores, runs, tmp_path):
    from capsprep.train.eval.report import evaluate

    run = tmp_path / "e"
    shutil.copytree(runs / "capsule", run)
    res = evaluate(stores, run, compare=(runs / "states",))
    results = json.loads((run / "results.json").read_text())
    assert list(results) == ["capsule", "states", "const_vel_heading", "physics_oracle"]
    assert results["states"]["ade"] != results["capsule"]["ade"]
    n = {r["n"] for r in results.values()}
    assert len(n) == 1 and n.pop() == int(load_split(stores, "val").index.map_ok.sum())
    assert all(len(r["ade"]) == 6 and len(r["fde"]) == 6 for r in results.values())
    # Oracle <= constant velocity at every horizon: it picks the best of four models, CVH included.
    assert all(o <= c + 1e-9 for o, c in zip(results["physics_oracle"]["fde"], results["const_vel_heading"]["fde"]))
    assert "Const. vel. & heading" in res["table"] and "States only" in res["table"]
    assert "of constant velocity" in res["table"] and "the map's gain over States only" in res["table"]
    for png in ("ade_fde.png", "trajectories.png"):
        assert (run / png).stat().st_size > 1000


def test_a_model_that_starts_at_constant_velocity_keeps_it_when_training_only_hurts(stores, tmp_path):
    """Zero decoder + cv prior: the untrained model is constant velocity and the first candidate for
    best.pt. An epoch at an absurd learning rate validates worse, so best.pt stays epoch 0, and it
    predicts the last observed velocity times t."""
    from capsprep.train.engine.checkpoint import load_model
    from capsprep.train.engine.inference import predict, raw_states_of

    cfg = dataclasses.replace(TINY, epochs=1, lr=0.5, check_map_path=False,
                              model=ModelConfig(name="states", prior="cv", decoder_init="zero"))
    res = fit(stores, tmp_path / "r", cfg, progress=False)
    ck = checkpoint.load(tmp_path / "r" / "best.pt")
    assert ck["epoch"] == 0 and res["history"][0]["val_ade"][-1] > ck["best_ade6"] == res["best_ade6"]
    model, _ = load_model(tmp_path / "r" / "best.pt")
    data = load_split(stores, "val")
    rows, pred = predict(model, ShardStream(data, buffer=0, shuffle=False, rows=data.rows[:32]), 32)
    v = raw_states_of(data, rows)[:, -1, 0:2]
    t = np.arange(1, 13) / 2.0
    assert np.allclose(pred, v[:, None, :] * t[None, :, None], atol=1e-3)


def test_the_yardstick_gives_the_ratios_to_the_baselines_and_the_maps_gain():
    from capsprep.train.eval.report import yardstick, yardstick_line

    r = {"capsule": {"ade": [0.2, 1, 1, 1, 1, 2.0], "fde": [0.3, 1, 1, 1, 1, 6.0]},
         "states": {"ade": [0.2, 1, 1, 1, 1, 2.2], "fde": [0.3, 1, 1, 1, 1, 8.0]},
         "const_vel_heading": {"ade": [0.4, 1, 1, 1, 1, 4.0], "fde": [0.5, 1, 1, 1, 1, 10.0]},
         "physics_oracle": {"ade": [0.1, 1, 1, 1, 1, 2.5], "fde": [0.2, 1, 1, 1, 1, 7.5]}}
    y = yardstick(r, "capsule", "states")
    assert y["ade6_cv"] == pytest.approx(0.5) and y["fde6_cv"] == pytest.approx(0.6)
    assert y["ade6_oracle"] == pytest.approx(0.8) and y["fde6_oracle"] == pytest.approx(0.8)
    assert y["map_gain_fde6"] == pytest.approx(0.25)
    assert y["worst_ade_cv"] == pytest.approx(1.0)  # level with constant velocity at 2-5 s
    assert "map_gain_fde6" not in yardstick(r, "capsule")
    assert "+25.0 %" in yardstick_line(r, "capsule", "states")


def test_non_finite_loss_stops_the_run_and_saves_the_batch(stores, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(stores / "render", out / "render")
    grp = zarr.open_group(out / "render" / "train.zarr", mode="r+")
    s = grp["states"][:]
    s[:] = np.nan
    grp["states"][:] = s
    with pytest.raises(CapsprepError, match="non-finite loss"):
        fit(out, tmp_path / "nan", dataclasses.replace(TINY, epochs=1), progress=False)
    assert json.loads((tmp_path / "nan" / "nonfinite_batch.json").read_text())["rows"]


def test_a_store_of_another_schema_version_is_refused(stores, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(stores / "render", out / "render")
    zarr.open_group(out / "render" / "val.zarr", mode="r+").attrs["schema_version"] = 99
    with pytest.raises(CapsprepError, match="schema v99"):
        load_split(out, "val")


def test_an_empty_split_after_filtering_is_refused(stores, tmp_path):
    import pyarrow.parquet as pq

    out = tmp_path / "out"
    shutil.copytree(stores / "render", out / "render")
    p = out / "render" / "val.index.parquet"
    t = pq.read_table(p)
    import pyarrow as pa

    t = t.set_column(t.schema.get_field_index("map_ok"), "map_ok", pa.array([False] * len(t)))
    pq.write_table(t.replace_schema_metadata(pq.read_schema(p).metadata), p)
    with pytest.raises(CapsprepError, match="no samples left"):
        load_split(out, "val")


def test_a_checkpoint_whose_weights_are_another_models_is_refused(runs, tmp_path):
    from capsprep.train.engine.checkpoint import load_model

    ck = checkpoint.load(runs / "states" / "best.pt")
    ck["config"]["model"]["name"] = "capsule"  # a states-only checkpoint presented as a capsule one
    checkpoint.save(tmp_path / "best.pt", ck)
    with pytest.raises(CapsprepError, match="weights of another model than its config's 'capsule'"):
        load_model(tmp_path / "best.pt")


def test_a_validation_store_is_read_as_the_models_layers_by_name_and_one_without_them_is_refused(stores, tmp_path):
    """The model's channels are the training store's layers, by name and order: a validation store that holds
    them in another order is read in the model's order, and one that lacks one is refused, naming both."""
    from capsprep.train.data.stream import with_layers

    out = tmp_path / "out"
    shutil.copytree(stores / "render", out / "render")
    grp = zarr.open_group(out / "render" / "train_val.zarr", mode="r+")
    names = list(grp.attrs["layer_names"])
    grp.attrs["layer_names"] = list(reversed(names))
    assert with_layers(load_split(out, "train_val"), names).layer_index == tuple(reversed(range(len(names))))
    fit(out, tmp_path / "r", dataclasses.replace(TINY, epochs=1), progress=False)
    grp.attrs["layer_names"] = [n if n != "walkway" else "stop_line" for n in names]
    held = ",".join(n if n != "walkway" else "stop_line" for n in names)
    with pytest.raises(CapsprepError, match=f"holds the layers {held}, not walkway: render it with --layers "
                                            f"{','.join(names)}"):
        fit(out, tmp_path / "r2", dataclasses.replace(TINY, epochs=1), progress=False)
    # states only reads no layers: it trains on the same stores
    fit(out, tmp_path / "s", dataclasses.replace(TINY, epochs=1, model=ModelConfig(name="states")), progress=False)


def test_a_fraction_of_the_training_split_is_a_seeded_subset(stores):
    from capsprep.train.engine.fit import _subset

    data = load_split(stores, "train")
    quarter = _subset(data, None, 0, 0.25)
    assert len(quarter) == round(0.25 * len(data.rows)) and np.isin(quarter, data.rows).all()
    assert np.array_equal(quarter, _subset(data, None, 0, 0.25))
    assert not np.array_equal(quarter, _subset(data, None, 1, 0.25))


@pytest.mark.slow
# steps enough to reach a tenth with room (measured: capsule 0.003 of the first loss at 100, resnet50 0.04 at 100)
@pytest.mark.parametrize("name, steps", [("capsule", 100), ("resnet50", 100), ("states", 300)])
def test_every_model_overfits_a_batch_of_16_real_samples(overfit_16, name, steps):
    run = overfit_16(name, steps)  # the capsule run is shared with test_map_path's map-effect check
    # the loss of the last step taken, as measured before it: <= a tenth of the first
    assert run.losses[-1] <= 0.1 * run.losses[0], (run.losses[0], run.losses[-1])


def _damage(path, how: str) -> None:
    data = bytearray(path.read_bytes())
    if how == "truncate":
        path.write_bytes(bytes(data[: len(data) // 2]))
    else:  # one flipped byte in the middle, as a bad sector or a bit flip in a copy leaves it
        data[len(data) // 2] ^= 0xFF
        path.write_bytes(bytes(data))


@pytest.mark.parametrize("how", ["truncate", "flip"])
def test_a_damaged_last_checkpoint_on_resume_is_one_line_pointing_at_a_sound_best(stores, runs, tmp_path, how):
    from . import cli

    run = tmp_path / "run"
    shutil.copytree(runs / "capsule", run)
    _damage(run / "last.pt", how)
    before = (run / "last.pt").read_bytes()
    r = cli.capstrain("fit", "--profile", "quick", "--out", stores, "--run-dir", run, "--resume")
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert f"checkpoint {run / 'last.pt'} is damaged" in lines[0]
    assert "best.pt is sound (epoch 1): copy it over last.pt" in lines[0]
    assert (run / "last.pt").read_bytes() == before  # nothing written over it


@pytest.mark.parametrize("how", ["truncate", "flip"])
def test_a_damaged_best_checkpoint_is_refused_by_eval_predict_and_summary(stores, runs, tmp_path, how):
    from . import cli

    run = tmp_path / "run"
    shutil.copytree(runs / "capsule", run)
    _damage(run / "best.pt", how)
    for args in (("eval",), ("predict",), ("summary", "--health")):
        r = cli.capstrain(*args, "--out", stores, "--run-dir", run)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr, (args, r.stderr[-2000:])
        assert f"checkpoint {run / 'best.pt'} is damaged" in lines[0] and "restore it from a copy" in lines[0]
    assert not (run / "results.json").exists()


def test_a_checkpoint_written_before_checksums_still_loads(runs, tmp_path):
    from capsprep.train.engine.checkpoint import load_model

    ck = checkpoint.load(runs / "states" / "best.pt")
    torch.save(ck, tmp_path / "best.pt")  # the plain format of earlier releases
    model, cfg = load_model(tmp_path / "best.pt")
    assert cfg.model.name == "states" and all(torch.equal(model.state_dict()[k], v) for k, v in ck["model"].items())


def test_every_ablation_variant_is_a_valid_fit_command_and_has_its_states_twin_where_named():
    from bench.ablate import CHOSEN, VARIANTS, flags
    from capsprep.train.cli import fit as fit_command

    for name, variant_flags in VARIANTS.items():
        ctx = fit_command.make_context("fit", list(variant_flags))  # raises on a typo or a bad value
        assert ctx.params["frame"] in ("global", "agent"), name
    assert flags(CHOSEN, augment="d4")[-7:] == ("--augment", "--augment-group", "d4", "--z-norm", "batch", "--prior",
                                                "cv")
    twins = [n for n in VARIANTS if not n.startswith("states:") and "states: " + n in VARIANTS]
    assert len(twins) >= 3  # the map's gain is measured for the chosen recipe, plain and the one before


def test_a_store_of_other_windows_trains_predicts_its_own_future_and_reports_its_own_horizons(tiny_root, tmp_path):
    """tracks --history-s 3 --future-s 4: 7 observed steps, 8 future points. The model takes its future from the
    store, the metrics and the report their horizons from it (1-4 s), and a validation store of other windows is
    refused in one line before any run file is written."""
    from capsprep.pipeline.config import RenderConfig, TracksConfig
    from capsprep.pipeline.stages.baselines import run_baselines
    from capsprep.pipeline.stages.render import run_render
    from capsprep.pipeline.stages.states import run_states
    from capsprep.pipeline.stages.tracks import run_tracks
    from tests.cli import capstrain

    out = tmp_path / "out"
    for split in ("train", "train_val", "val"):
        run_tracks(tiny_root, "v1.0-trainval", out, split, TracksConfig(history_s=3.0, future_s=4.0))
    for split in ("train", "train_val", "val"):
        run_states(out, split)
        run_render(tiny_root, out, split, RenderConfig(), progress=False)
    run_baselines(tiny_root, "v1.0-trainval", out, "val")
    assert zarr.open_group(out / "render" / "val.zarr", mode="r").attrs["dims"] == {"T": 7, "F": 8}
    run = tmp_path / "run"
    r = capstrain("fit", "--out", out, "--run-dir", run, "--epochs", "1", "--max-train-samples", "16",
                  "--max-val-samples", "8", "--batch-size", "8")
    assert r.returncode == 0, r.stderr
    assert "val ADE@4s" in r.stdout and "fit: best val ADE@4s" in r.stdout
    r = capstrain("eval", "--run-dir", run)  # the run records its stores: --out is not asked for again
    assert r.returncode == 0, r.stderr
    r = capstrain("eval", "--out", tmp_path / "elsewhere", "--run-dir", run)
    assert r.returncode != 0 and "this run trained on" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    results = json.loads((run / "results.json").read_text())
    assert all(len(v["ade"]) == len(v["fde"]) == 4 for v in results.values())
    assert "| model | 1 s | 2 s | 3 s | 4 s |" in (run / "results.md").read_text()
    # a validation split of the default windows beside a training split of these: one line, no run dir
    run_tracks(tiny_root, "v1.0-trainval", out, "train_val", TracksConfig(), overwrite=True)
    run_states(out, "train_val", overwrite=True)
    run_render(tiny_root, out, "train_val", RenderConfig(), overwrite=True, progress=False)
    r = capstrain("fit", "--out", out, "--run-dir", tmp_path / "other", "--epochs", "1", "--batch-size", "8")
    assert r.returncode != 0 and len(r.stderr.strip().splitlines()) == 1 and "--future-s" in r.stderr
    assert not [p.name for p in (tmp_path / "other").iterdir() if p.name != ".locks"]  # no run file, only its lock


def test_weight_decay_makes_the_optimiser_adamw_and_pulls_the_weights_towards_zero(stores, tmp_path):
    from capsprep.train.engine.checkpoint import load as load_checkpoint
    from tests.cli import capstrain

    ck = {}
    for wd in ("0", "0.5"):
        run = tmp_path / f"wd{wd}"
        r = capstrain("fit", "--out", stores, "--run-dir", run, "--epochs", "1", "--max-train-samples", "16",
                      "--max-val-samples", "8", "--batch-size", "8", "--lr", "0.001", "--weight-decay", wd,
                      "--model", "states", "--no-augment")
        assert r.returncode == 0, r.stderr
        ck[wd] = load_checkpoint(run / "last.pt")
    assert "weight_decay" not in ck["0"]["optimizer"]["param_groups"][0] or \
        ck["0"]["optimizer"]["param_groups"][0]["weight_decay"] == 0
    assert ck["0.5"]["optimizer"]["param_groups"][0]["weight_decay"] == 0.5

    def norm(c):
        return sum(float((v.float() ** 2).sum()) for k, v in c["model"].items() if k.endswith("weight"))

    assert norm(ck["0.5"]) < norm(ck["0"])  # same seed, same steps: only the decay differs
    r = capstrain("fit", "--out", stores, "--run-dir", tmp_path / "bad", "--weight-decay", "nan")
    assert r.returncode == 2 and "Traceback" not in r.stderr


def test_a_warm_up_raises_the_lr_linearly_to_the_profiles_then_leaves_the_schedule_alone(stores, tmp_path):
    from capsprep.train.engine.checkpoint import load as load_checkpoint
    from capsprep.train.engine.epoch import warmup_factor
    from tests.cli import capstrain

    assert [warmup_factor(s, 4) for s in range(6)] == [0.25, 0.5, 0.75, 1.0, 1.0, 1.0]
    assert warmup_factor(0, 0) == 1.0
    lrs = {}
    for steps in (0, 100):  # 16 samples in batches of 8: two steps an epoch, both inside a warm-up of 100
        run = tmp_path / f"warm{steps}"
        r = capstrain("fit", "--out", stores, "--run-dir", run, "--epochs", "1", "--max-train-samples", "16",
                      "--max-val-samples", "8", "--batch-size", "8", "--lr", "0.001", "--warmup-steps", str(steps),
                      "--model", "states")  # two steps at 1e-5 leave a map path too still for the dead-map check
        assert r.returncode == 0, r.stderr
        lrs[steps] = load_checkpoint(run / "last.pt")["optimizer"]["param_groups"][0]["lr"]
    assert lrs[0] == pytest.approx(1e-3) and lrs[100] == pytest.approx(1e-3 * 2 / 100)
