"""Several stores in one run (`fit --also-train`): each store's samples an epoch as its weight says, every one
exactly once at weight 1 (over ranks, each rank as many), tagged with its store, and the run's records name its
sources."""

from __future__ import annotations

import dataclasses
import json
from collections import Counter

import numpy as np
import pytest

from capsprep.pipeline.errors import CapsprepError
from capsprep.train.config import PROFILES
from capsprep.train.data.mixture import Mixture, check_compatible, parse_spec, pass_rows
from capsprep.train.data.stream import ShardStream, load_split, loader
from capsprep.train.engine.fit import fit
from tests import cli


def test_a_spec_is_out_split_and_an_optional_weight():
    assert parse_spec("data/other:train") == ("data/other", "train", 1.0)
    assert parse_spec("s3://bucket/out:train_val@0.25") == ("s3://bucket/out", "train_val", 0.25)
    assert parse_spec("/a@b/out:val@2") == ("/a@b/out", "val", 2.0)
    for bad, why in (("data/other", "expected OUT:SPLIT"), ("s3://bucket/out", "expected OUT:SPLIT"),
                     ("o:train@x", "is not a number"), ("o:train@0", "finite number in"),
                     ("o:train@nan", "finite number in"), ("o:train@1e15", r"finite number in \(0, 100\]"),
                     ("o:tran", "SPLIT one of")):
        with pytest.raises(CapsprepError, match=why):
            parse_spec(bad)


def test_a_weight_that_gives_no_sample_an_epoch_is_refused():
    from capsprep.train.data.mixture import samples_of

    assert samples_of(40, 2.5, "o:train@2.5") == 100 == sum(len(p) for p in pass_rows(np.arange(40), 2.5, 0, 0, 1))
    with pytest.raises(CapsprepError, match="gives none an epoch: use a weight of at least 0.025"):
        samples_of(40, 0.01, "o:train@0.01")


def test_a_weight_gives_whole_passes_and_a_seeded_share_drawn_anew_each_epoch():
    rows = np.arange(100, 140)
    assert [p.tolist() for p in pass_rows(rows, 1.0, 0, 0, 1)] == [rows.tolist()]
    half = pass_rows(rows, 0.5, 0, 0, 1)
    assert len(half) == 1 and len(half[0]) == 20 and set(half[0]) <= set(rows)
    assert np.array_equal(half[0], pass_rows(rows, 0.5, 0, 0, 1)[0])  # every rank and worker draws the same
    assert not np.array_equal(half[0], pass_rows(rows, 0.5, 0, 1, 1)[0])  # another epoch, another share
    assert [len(p) for p in pass_rows(rows, 2.5, 0, 0, 1)] == [40, 40, 20]


def _mixture(stores, rank: int = 0, world: int = 1, weights=(1.0,)) -> Mixture:
    own, other = load_split(stores, "train"), load_split(stores, "train_val")
    streams = [ShardStream(d, seed=3, buffer=32, ranks=(rank, world), images=False) for d in (own, other)]
    return Mixture(streams, [1.0, *weights], [len(own.index), len(other.index)], ["run", "other"])


def test_every_sample_of_every_store_is_seen_an_epoch_and_every_rank_gets_as_many(stores):
    own, other = load_split(stores, "train"), load_split(stores, "train_val")
    for epoch in (0, 1):
        seen: Counter = Counter()
        for rank in (0, 1):
            m = _mixture(stores, rank, world=2)
            m.set_epoch(epoch)
            batches = loader(m, 16, workers=2)
            ids = [[int(i) for i in rows] for rows, *_ in batches]
            assert len(ids) == len(batches) and sum(map(len, ids)) == len(m)  # each rank the same
            seen.update(i for b in ids for i in b)
        offset = len(own.index)
        want = Counter([*own.rows.tolist(), *(offset + other.rows).tolist()])
        assert set(seen) == set(want) and seen.total() - want.total() < 2  # DistributedSampler's padding
        one = _mixture(stores)  # one process: exactly once
        one.set_epoch(epoch)
        assert Counter(int(i) for rows, *_ in loader(one, 16, workers=2) for i in rows) == want
        ids = np.array(sorted(seen))
        assert (m.source_of(ids) == (ids >= offset)).all()  # the store of each row, from its id


def test_a_stores_weight_sets_its_share_of_the_epoch_and_the_batches_mix_the_stores(stores):
    own, other = load_split(stores, "train"), load_split(stores, "train_val")
    m = _mixture(stores, weights=(1.5,))
    assert len(m) == len(own.rows) + int(round(1.5 * len(other.rows)))
    batches = [m.source_of(rows.numpy()) for rows, *_ in loader(m, 16)]
    counts = np.bincount(np.concatenate(batches), minlength=2)
    assert counts.tolist() == [len(own.rows), int(round(1.5 * len(other.rows)))]
    share = counts[1] / counts.sum()
    early = np.concatenate(batches[: len(batches) // 3])
    assert abs(early.mean() - share) < 0.2  # interleaved, not one store after the other


def test_a_store_rendered_another_way_is_refused_naming_what_differs(stores):
    own = load_split(stores, "train")
    other = dataclasses.replace(own, attrs={**own.attrs, "layer_names": ["lane", "agent"]})
    with pytest.raises(CapsprepError, match=r"its layer_names is \['lane', 'agent'\], the run's training store's"):
        check_compatible(own, other, "x:train")


@pytest.mark.slow  # a 1-epoch fit on two stores, and its summary (~15 s)
def test_a_run_on_two_stores_records_them_and_counts_each_stores_samples(stores, tmp_path):
    cfg = dataclasses.replace(PROFILES["quick"], epochs=1, batch_size=8, max_train_samples=24, max_val_samples=16,
                              also_train=(f"{stores}:val@0.5",))
    fit(stores, tmp_path / "r", cfg, progress=False)
    rec = json.loads((tmp_path / "r" / "metrics.jsonl").read_text().splitlines()[0])
    n_val = len(load_split(stores, "val").rows)
    assert rec["train_samples_by_store"] == {"run": 24, f"{stores}:val@0.5": int(round(0.5 * n_val))}
    extra = json.loads((tmp_path / "r" / "splits.json").read_text())["also_train"][0]
    assert extra["split"] == "val" and extra["weight"] == 0.5 and extra["samples"] == n_val
    assert json.loads((tmp_path / "r" / "config.json").read_text())["also_train"] == [f"{stores}:val@0.5"]
    summary = cli.capstrain("summary", "--run-dir", tmp_path / "r")
    assert f"trained on train, + {stores}:val@0.5 ({n_val} samples, weight 0.5); selected on train_val" in \
        summary.stdout
    with pytest.raises(CapsprepError, match="it is the run's validation split"):
        fit(stores, tmp_path / "v", dataclasses.replace(cfg, also_train=(f"{stores}:train_val",)), progress=False)


def test_a_resumed_run_refuses_an_also_train_store_rendered_again_since():
    from capsprep.train.engine.checkpoint import check_trained_stores

    trained = {"train": "a", "val": "b", "also_train": ["c", "d"]}
    check_trained_stores(trained, dict(trained), "last.pt", allow=False)
    with pytest.raises(CapsprepError, match=r"--also-train store 2 \(d -> e\) were rendered again"):
        check_trained_stores(trained, {**trained, "also_train": ["c", "e"]}, "last.pt", allow=False)
    check_trained_stores(trained, {**trained, "also_train": ["c", "e"]}, "last.pt", allow=True)
