"""`bench.transfer`'s groups: a dataroot cut to some places holds exactly their scenes in the challenge's split,
and the devkit reads it."""

from __future__ import annotations

import json

from bench.transfer import group_root, locations


def test_a_group_dataroot_holds_only_its_places_scenes_and_the_devkit_reads_its_split(synth_root, tmp_path):
    from nuscenes.eval.prediction.splits import get_prediction_challenge_split

    where = locations(synth_root, "v1.0-trainval")
    place = sorted(set(where.values()))[0]
    root = group_root(synth_root, "v1.0-trainval", (place,), tmp_path / "g")
    scenes = json.loads((root / "maps" / "prediction" / "prediction_scenes.json").read_text())
    every = json.loads((synth_root / "maps" / "prediction" / "prediction_scenes.json").read_text())
    assert set(scenes) == {s for s in every if where[s] == place} and 0 < len(scenes) < len(every)
    tokens = get_prediction_challenge_split("train", str(root))
    assert tokens and set(tokens) <= {t for s in scenes.values() for t in s}
    assert (root / "v1.0-trainval").resolve() == (synth_root / "v1.0-trainval").resolve()  # linked, not copied


def test_each_route_has_its_flags_and_a_map_only_route_is_compared_with_scratchs_states_run(tmp_path):
    from bench.transfer import crops_run, jobs, table

    runs = tmp_path / "runs"
    every = jobs(tmp_path / "pre", runs, 0, crops=True, finetune_lr="1e-4", dropouts=("0.75",), encoder_only=True,
                 keep_standardisation=True, z_floor="0.01")
    _, crops = every["encoder from crops", 0.1, "map"]
    assert crops[-4:] == ("--init-from", str(crops_run(runs, 0)), "--init-parts", "encoder")
    assert ("encoder from crops", 0.1, "states") not in every  # the map encoder's routes: the map model only
    assert ("scratch, map dropout 0.75", 1.0, "states") not in every
    assert every["fine-tuned, lr 1e-4", 0.25, "states"][1][-2:] == ("--lr", "1e-4")
    assert every["fine-tuned, encoder only", 0.1, "map"][1][-3:] == (str(runs / "pretrain-map-s0"), "--init-parts",
                                                                   "encoder")
    assert every["scratch, map dropout 0.75", 0.25, "map"][1][-2:] == ("--map-dropout", "0.75")
    assert every["fine-tuned, kept standardisation", 1.0, "states"][1][-1] == "--keep-standardisation"
    floor_pre, floor_flags = every["pretrain", 1.0, "map, z floor"]
    assert floor_flags[-2:] == ("--z-floor", "0.01")  # the floor's fine-tuning starts from a run with the floor
    assert every["fine-tuned, z floor 0.01", 0.1, "map"][1][-4:] == ("--z-floor", "0.01", "--init-from", str(floor_pre))

    def row(ade):
        return {"ade": [ade] * 6, "fde": [2 * ade] * 6}

    results = {0: {("scratch", 0.1, "map"): row(3.0), ("scratch", 0.1, "states"): row(3.2),
                   ("scratch, map dropout 0.75", 0.1, "map"): row(2.9), ("fine-tuned", 0.1, "states"): row(2.5),
                   ("fine-tuned, z floor 0.01", 0.1, "map"): row(2.4), "cv": {0.1: row(5.0)}}}
    text = table(results, [0])
    line, = [x for x in text.splitlines() if "dropout 0.75" in x]
    assert "| 2.90/5.80 |" in line and "| 3.20/6.40 |" in line and "+9.4 %" in line and "-3.3 %" in line
    line, = [x for x in text.splitlines() if "z floor" in x]
    assert "| 2.50/5.00 |" in line and "+4.0 %" in line  # beside fine-tuning's states run, not scratch's
