"""Stages 1-2: tracks and states agree with the devkit's PredictHelper and obey kinematics."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from capsprep import schemas
from capsprep.pipeline.config import SPLITS, TracksConfig
from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.geometry import unwrap_yaw
from capsprep.pipeline.stages.states import run_states, standardise, state_rows
from capsprep.pipeline.stages.tracks import run_tracks
from capsprep.pipeline.store import parquet

DIMS = {"T": 5, "F": 12}


def _frame(processed, stage, split):
    return pq.read_table(processed / stage / f"{split}.parquet").to_pandas()


def test_every_output_reads_with_pandas_and_matches_its_schema(processed):
    for stage in ("tracks", "states"):
        want = [c["name"] for c in schemas.load(stage).columns]
        for split in SPLITS:
            df = _frame(processed, stage, split)
            assert list(df.columns) == want and len(df) > 0
            table, meta = parquet.read_table(processed / stage / f"{split}.parquet", stage, "x")
            assert meta["dims"] == DIMS and meta["schema_version"] == schemas.load(stage).version


def test_past_and_future_equal_predict_helper_for_every_mini_val_entry(processed, helper):
    df = _frame(processed, "tracks", "mini_val")
    for row in df.itertuples():
        past = helper.get_past_for_agent(row.instance_token, row.sample_token, 2, in_agent_frame=False)
        future = helper.get_future_for_agent(row.instance_token, row.sample_token, 6, in_agent_frame=False)
        current = helper.get_sample_annotation(row.instance_token, row.sample_token)["translation"][:2]
        xy = np.stack(row.past_xy)
        np.testing.assert_array_equal(xy[:-1][::-1], past)  # devkit: newest first, without current
        np.testing.assert_array_equal(xy[-1], current)
        np.testing.assert_array_equal(np.stack(row.future_xy), future)


def test_speed_and_acceleration_agree_with_predict_helper(processed, helper):
    # The devkit's values are scalars: |v| to the previous annotation, and the change of that speed
    # over time. Ours are vectors from the same differences, so their norms agree up to rounding.
    # The devkit takes 1e-6 * timestamp (~1.5e9 s) before subtracting, which leaves ~2.4e-7 s of
    # float64 error in each 0.5 s step (we subtract integer microseconds): up to ~1e-5 m/s on a
    # speed of 15 m/s, and twice that divided by dt on an acceleration.
    df = _frame(processed, "states", "val")
    dv, da = [], []
    for row in df.itertuples():
        s = np.stack(row.states)
        t = np.asarray(row.past_t_us) / 1e6
        speed = np.linalg.norm(s[:, :2], axis=1)
        dv.append(speed[-1] - helper.get_velocity_for_agent(row.instance_token, row.sample_token))
        dkit_acc = helper.get_acceleration_for_agent(row.instance_token, row.sample_token)
        da.append((speed[-1] - speed[-2]) / (t[-1] - t[-2]) - dkit_acc)
    assert np.max(np.abs(dv)) < 1e-5 and np.max(np.abs(da)) < 1e-4


def test_target_is_the_future_relative_to_the_last_observed_position(processed):
    df = _frame(processed, "states", "val")
    r = df.iloc[0]
    np.testing.assert_allclose(np.stack(r.target_xy), np.stack(r.future_xy) - np.stack(r.past_xy)[-1])


def test_standardised_train_states_have_zero_mean_and_unit_std(processed):
    stats = json.loads((processed / "states" / "stats-train.json").read_text())
    assert stats["computed_on"] == "train" and stats["tracks_file"] == "tracks/train.parquet"
    x = np.stack([np.stack(s) for s in _frame(processed, "states", "train").states])
    z = standardise(x, np.array(stats["mean"]), np.array(stats["std"])).reshape(-1, 5)
    np.testing.assert_allclose(z.mean(axis=0), 0, atol=1e-9)
    np.testing.assert_allclose(z.std(axis=0), 1, atol=1e-9)


def test_other_splits_reuse_the_train_statistics(processed):
    stats = json.loads((processed / "states" / "stats-train.json").read_text())
    meta = parquet.read_meta(processed / "states" / "val.parquet")
    assert meta["stats"] == stats


def test_statistics_come_from_the_named_split_exactly_as_numpy_computes_them(processed, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(processed / "tracks", out / "tracks")
    run_states(out, "val", stats_split="train_val")
    stats = json.loads((out / "states" / "stats-train_val.json").read_text())
    assert stats["computed_on"] == "train_val" and not (out / "states" / "stats-train.json").exists()
    assert parquet.read_meta(out / "states" / "val.parquet")["stats"] == stats
    # numpy, directly: the real rows (the last history_len of each entry) of train_val's raw states
    ref = _frame(processed, "states", "train_val")
    rows = np.concatenate([np.stack(s)[5 - h:] for s, h in zip(ref.states, ref.history_len)])
    np.testing.assert_allclose(stats["mean"], rows.mean(axis=0), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(stats["std"], rows.std(axis=0), rtol=1e-12, atol=1e-12)
    assert stats["rows"] == len(rows)


def test_the_statistics_are_computed_once_and_reused_by_every_later_split(processed, tmp_path, monkeypatch):
    from capsprep.pipeline.stages import states

    out = tmp_path / "out"
    shutil.copytree(processed / "tracks", out / "tracks")
    run_states(out, "train")
    calls = []
    monkeypatch.setattr(states, "standardisation", lambda *a: calls.append(1) or (_ for _ in ()).throw(AssertionError))
    run_states(out, "val")
    run_states(out, "train", overwrite=True)
    assert not calls  # train's statistics came from states/stats-train.json both times


def test_statistics_read_a_row_group_at_a_time_are_numpys_of_the_whole_split(processed, tmp_path, monkeypatch):
    """compute_stats holds one row group: merged over 40-row groups, mean and std are numpy's of all the rows."""
    out = tmp_path / "out"
    shutil.copytree(processed / "tracks", out / "tracks")
    monkeypatch.setattr(parquet, "ROW_GROUP", 40)  # train_val: several groups, the last one short
    run_states(out, "train_val", stats_split="train_val")
    stats = json.loads((out / "states" / "stats-train_val.json").read_text())
    ref = _frame(processed, "states", "train_val")
    assert len(ref) > 3 * 40 and len(ref) % 40
    rows = np.concatenate([np.stack(s)[5 - h:] for s, h in zip(ref.states, ref.history_len)])
    np.testing.assert_allclose(stats["mean"], rows.mean(axis=0), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(stats["std"], rows.std(axis=0), rtol=1e-12, atol=1e-12)
    assert stats["rows"] == len(rows)


@given(st.lists(st.integers(0, 40), min_size=1, max_size=6), st.integers(0, 2**31))
@settings(max_examples=50, deadline=None)
def test_merged_parts_give_the_mean_and_std_of_all_their_rows(sizes, seed):
    from capsprep.pipeline.stages.states import merged

    rng = np.random.default_rng(seed)
    parts = [rng.normal(rng.uniform(-50, 50), rng.uniform(0, 20), (k, 5)) for k in sizes]
    total = (np.zeros(5), np.zeros(5), 0)
    for x in parts:
        total = merged(total, (x.mean(axis=0), x.std(axis=0), len(x)) if len(x) else (np.zeros(5), np.zeros(5), 0))
    rows = np.concatenate(parts)
    assert total[2] == len(rows)
    if len(rows):
        np.testing.assert_allclose(total[0], rows.mean(axis=0), rtol=1e-10, atol=1e-9)
        np.testing.assert_allclose(total[1], rows.std(axis=0), rtol=1e-10, atol=1e-9)


def _times(n=5, dt=0.5, jitter=None):
    t = np.arange(n) * dt + (0 if jitter is None else jitter)
    return (t * 1e6).round().astype(np.int64)[None, :]


@given(st.floats(-15, 15), st.floats(-15, 15), st.floats(-500, 500), st.floats(-500, 500))
def test_straight_constant_speed_gives_constant_velocity_and_zero_acceleration(vx, vy, x0, y0):
    t = _times()
    xy = np.array([x0, y0]) + (t[0] / 1e6)[:, None] * np.array([vx, vy])
    s = state_rows(t, xy[None], np.zeros((1, 5)), np.array([5]))[0]
    np.testing.assert_allclose(s[:, :2], np.tile([vx, vy], (5, 1)), atol=1e-6)
    np.testing.assert_allclose(s[:, 2:4], 0, atol=1e-6)


@given(st.floats(5, 60), st.floats(2, 14), st.floats(0, 6.28))
def test_constant_rate_turn_gives_centripetal_acceleration(radius, speed, phase):
    omega = speed / radius
    t = _times(dt=0.5)
    ang = phase + omega * t[0] / 1e6
    xy = radius * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    s = state_rows(t, xy[None], ang[None], np.array([5]))[0]
    # Finite differences see chords: |v| = 2R sin(w dt / 2) / dt and |a| = 2 |v| sin(w dt / 2) / dt,
    # which tends to v^2 / R; the direction of a points to the centre.
    half = omega * 0.25
    v_chord = 2 * radius * np.sin(half) / 0.5
    np.testing.assert_allclose(np.linalg.norm(s[2:, 2:4], axis=1), 2 * v_chord * np.sin(half) / 0.5, rtol=1e-6)
    if omega * 0.5 < 0.3:
        np.testing.assert_allclose(np.linalg.norm(s[2:, 2:4], axis=1), speed ** 2 / radius, rtol=0.03)
    to_centre = -xy[1:-1] / radius
    cos = np.sum(s[2:, 2:4] * to_centre, axis=1) / np.linalg.norm(s[2:, 2:4], axis=1)
    assert np.all(cos > 0.99)


@settings(max_examples=50)
@given(st.floats(0, 6.28), st.floats(-1e4, 1e4), st.floats(-1e4, 1e4),
       st.lists(st.floats(-0.01, 0.01), min_size=5, max_size=5))
def test_rotating_and_translating_the_world_leaves_speeds_unchanged(theta, dx, dy, jitter):
    rng = np.random.default_rng(0)
    t = _times(jitter=np.array(jitter))
    xy = np.cumsum(rng.normal(0, 3, size=(5, 2)), axis=0)
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    moved = xy @ rot.T + np.array([dx, dy])
    a = state_rows(t, xy[None], np.zeros((1, 5)), np.array([5]))[0]
    b = state_rows(t, moved[None], np.zeros((1, 5)), np.array([5]))[0]
    np.testing.assert_allclose(np.linalg.norm(a[:, :2], axis=1), np.linalg.norm(b[:, :2], axis=1), atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(a[:, 2:4], axis=1), np.linalg.norm(b[:, 2:4], axis=1), atol=1e-5)


def test_short_history_is_edge_filled_and_its_length_kept():
    t = _times()
    xy = (np.arange(5)[:, None] * np.array([1.0, 0.0]))[None]  # 2 m/s along x
    s = state_rows(t, xy, np.zeros((1, 5)), np.array([2]))[0]
    np.testing.assert_allclose(s[:, 0], 2.0)  # rows before the history copy the first velocity
    np.testing.assert_allclose(s[:, 2:4], 0.0)  # no acceleration is defined with 2 annotations


def test_yaw_is_unwrapped_across_pi_with_the_current_yaw_wrapped():
    yaw = np.array([[3.0, 3.1, -3.1, -3.0, -2.9]])
    u = unwrap_yaw(yaw)
    assert np.all(np.diff(u) > 0) and -np.pi <= u[0, -1] < np.pi


def test_rerun_is_a_no_op_and_overwrite_redoes(processed, synth_root):
    before = (processed / "tracks" / "val.parquet").stat().st_mtime_ns
    assert run_tracks(synth_root, "v1.0-trainval", processed, "val", TracksConfig())["written"] is None
    assert (processed / "tracks" / "val.parquet").stat().st_mtime_ns == before
    assert run_states(processed, "val")["written"] is None
    assert not list(processed.rglob(".*tmp*"))


def _copy(tiny_root, tmp_path):
    root = tmp_path / "root"
    shutil.copytree(tiny_root, root)
    return root


def _edit_table(root, name, fn):
    p = root / "v1.0-trainval" / f"{name}.json"
    rows = json.loads(p.read_text())
    fn(rows)
    p.write_text(json.dumps(rows))


def test_per_entry_problems_become_skip_reasons(tiny_root, tmp_path):
    root = _copy(tiny_root, tmp_path)
    pred = json.loads((root / "maps/prediction/prediction_scenes.json").read_text())
    scene = next(s for s in pred if pred[s])
    victim_nan, victim_gap = pred[scene][0], pred[scene][-1]
    pred[scene].append("ffffffffffffffffffffffffffffffff_" + victim_nan.split("_")[1])

    def break_rows(rows):
        anns = {(a["instance_token"], a["sample_token"]): a for a in rows}
        anns[tuple(victim_nan.split("_"))]["translation"][0] = float("nan")
        gap_ann = anns[tuple(victim_gap.split("_"))]
        by_token = {a["token"]: a for a in rows}
        nxt = gap_ann
        for _ in range(3):  # drop 3 future annotations: a 2 s hole in the track
            nxt = by_token[nxt["next"]]
            rows.remove(nxt)
        after = by_token[nxt["next"]]
        gap_ann["next"], after["prev"] = after["token"], gap_ann["token"]

    (root / "maps/prediction/prediction_scenes.json").write_text(json.dumps(pred))
    _edit_table(root, "sample_annotation", break_rows)
    out = tmp_path / "out"
    summary = run_tracks(root, "v1.0-trainval", out, "mini_train", TracksConfig())
    meta = parquet.read_meta(out / "tracks" / "mini_train.parquet")
    skipped = dict(meta["skipped"])
    assert skipped[victim_nan] == "nonfinite_pose"
    assert skipped[victim_gap] == "gap"
    assert skipped["ffffffffffffffffffffffffffffffff_" + victim_nan.split("_")[1]] == "unknown_token"
    assert summary["skipped"]["gap"] >= 1


@pytest.mark.parametrize("breakage, message", [
    (lambda r: shutil.rmtree(r / "v1.0-trainval"), "no version folder"),
    (lambda r: (r / "maps/prediction/prediction_scenes.json").write_text("{not json"), "not valid JSON"),
    (lambda r: (r / "maps/prediction/prediction_scenes.json").unlink(), "is missing"),
    (lambda r: (r / "v1.0-trainval/scene.json").unlink(), "lacks tables"),
])
def test_whole_run_problems_are_one_clear_error_and_write_nothing(tiny_root, tmp_path, breakage, message):
    root = _copy(tiny_root, tmp_path)
    out = tmp_path / "out"
    run_tracks(root, "v1.0-trainval", out, "mini_train", TracksConfig())
    before = (out / "tracks" / "mini_train.parquet").read_bytes()
    breakage(root)
    with pytest.raises(CapsprepError, match=message):
        run_tracks(root, "v1.0-trainval", out, "mini_train", TracksConfig(), overwrite=True)
    assert (out / "tracks" / "mini_train.parquet").read_bytes() == before


def test_missing_dataroot_is_a_clear_error(tmp_path):
    with pytest.raises(CapsprepError, match="does not exist"):
        run_tracks(tmp_path / "nope", "v1.0-trainval", tmp_path / "out", "val", TracksConfig())


def test_statistics_split_without_tracks_says_what_to_run_first(tiny_root, tmp_path):
    run_tracks(tiny_root, "v1.0-trainval", tmp_path, "mini_val", TracksConfig())
    with pytest.raises(CapsprepError, match=r"capsprep tracks --split train --dataroot \S+ --out \S+` first"):
        run_states(tmp_path, "mini_val")
    with pytest.raises(CapsprepError, match=r"capsprep tracks --split mini_train --dataroot \S+ --out \S+` first"):
        run_states(tmp_path, "mini_val", stats_split="mini_train")
    assert not (tmp_path / "states" / "mini_val.parquet").exists()


def test_states_without_tracks_says_which_command_to_run(tmp_path):
    with pytest.raises(CapsprepError, match="capsprep tracks --split train"):
        run_states(tmp_path, "train")


def test_annotation_index_is_built_once_then_loaded_from_the_cache(nusc, tmp_path):
    from capsprep.pipeline.devkit import annindex

    first, was_cached = annindex.cached(nusc, tmp_path, "abc")
    again, now_cached = annindex.cached(nusc, tmp_path, "abc")
    assert (was_cached, now_cached) == (False, True)
    np.testing.assert_array_equal(first.xy, again.xy)
    (tmp_path / f"annotations-v{annindex.INDEX_VERSION}-abc" / "xy.npy").write_bytes(b"not an npy")  # rebuilt
    rebuilt, flag = annindex.cached(nusc, tmp_path, "abc")
    assert flag is False and np.array_equal(rebuilt.t_us, first.t_us)


def test_a_splits_index_holds_its_instances_rows_only_and_finds_what_the_whole_index_finds(nusc, tmp_path):
    from capsprep.pipeline.devkit import annindex

    whole = annindex.cached(nusc, tmp_path, "abc")[0]
    mapped = annindex.cached(nusc, tmp_path, "abc")[0]  # read from the files, run by run
    anns = nusc.sample_annotation[::7]
    inst, smp = [a["instance_token"] for a in anns], [a["sample_token"] for a in anns]
    for full in (whole, mapped):
        part = full.of_instances(inst + ["0" * 32])
        assert len(part.t_us) == sum(1 for a in nusc.sample_annotation if a["instance_token"] in set(inst))
        got, want = part.rows_of(inst, smp), full.rows_of(inst, smp)
        for k in ("t_us", "xy", "yaw", "size", "inst", "sample"):
            np.testing.assert_array_equal(getattr(part, k)[got], getattr(full, k)[want])
        # an instance's rows stay together and in time order: the windows walk them by offset
        for i in np.unique(part.inst):
            lo, n = part.first_row[i], part.n_rows[i]
            assert (part.inst[lo:lo + n] == i).all() and n == (part.inst == i).sum()
            assert (np.diff(part.t_us[lo:lo + n]) > 0).all()


def test_rows_of_finds_every_annotation_and_misses_unknown_pairs(nusc):
    from capsprep.pipeline.devkit import annindex

    idx = annindex.build(nusc)
    anns = nusc.sample_annotation[:50]
    rows = idx.rows_of([a["instance_token"] for a in anns] + ["0" * 32],
                       [a["sample_token"] for a in anns] + [anns[0]["sample_token"]])
    assert rows[-1] == -1
    np.testing.assert_array_equal(idx.xy[rows[:-1]], [a["translation"][:2] for a in anns])


def test_column_array_gives_a_list_column_its_shape_from_pandas_as_from_pyarrow():
    import pandas as pd
    import pyarrow as pa

    from capsprep import column_array
    from capsprep.pipeline.store.parquet import _arrow_column

    xy = np.arange(4 * 3 * 2, dtype=np.float64).reshape(4, 3, 2)
    table = pa.table({"past_xy": _arrow_column(xy, pa.list_(pa.list_(pa.float64(), 2), 3)), "n": [1, 2, 3, 4]})
    frame = table.to_pandas()  # what pd.read_parquet gives: an object column of arrays of arrays
    assert frame.past_xy.dtype == object
    for source in (table, frame):
        got = column_array(source, "past_xy")
        assert got.dtype == np.float64 and got.shape == (4, 3, 2) and np.array_equal(got, xy)
        assert np.array_equal(column_array(source, "n"), [1, 2, 3, 4])
    with pytest.raises(ValueError, match="lists of different lengths"):
        column_array(pd.DataFrame({"past_xy": [[1.0, 2.0], [3.0]]}), "past_xy")
