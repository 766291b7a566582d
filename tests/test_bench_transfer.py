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
