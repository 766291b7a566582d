"""`capsprep metrics`: a submission scored by the nuScenes prediction challenge's own code.

The devkit's `compute_metrics` with `predict_2020_icra.json` (MinADE_K, MinFDE_K, MissRateTopK_2,
OffRoadRate) does the scoring; this module only checks the submission first, so that a bad one
gets one line instead of a traceback deep in the devkit, and writes the result atomically.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from capsprep.pipeline.devkit import door
from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.store.atomic import write_text

CONFIG = "predict_2020_icra.json"
MAX_MODES = 25  # nuscenes.eval.prediction.data_classes.MAX_NUMBER_OF_MODES
# (devkit metric name, our label, the k of each reported value): the challenge's headline numbers.
TABLE = (("MinADEK", "MinADE_{}", (1, 5, 10)), ("MinFDEK", "MinFDE_{}", (1, 5, 10)),
         ("MissRateTopK_2", "MissRate_2_{}", (1, 5, 10)), ("OffRoadRate", "OffRoadRate", (None,)))


def check_submission(records, allowed: set[tuple[str, str]], future_steps: int) -> None:
    """One CapsprepError naming the first bad record and what is wrong with it."""
    if not isinstance(records, list) or not records:
        raise CapsprepError("a submission is a non-empty JSON list of predictions")
    seen = set()
    for i, r in enumerate(records):
        where = f"prediction {i}"
        if not isinstance(r, dict) or not {"instance", "sample", "prediction", "probabilities"} <= set(r):
            raise CapsprepError(f"{where} needs the keys instance, sample, prediction, probabilities")
        key = (r["instance"], r["sample"])
        where = f"prediction {i} ({key[0]}_{key[1]})"
        if key not in allowed:
            raise CapsprepError(f"{where} is not an entry of this split")
        if key in seen:
            raise CapsprepError(f"{where} appears twice")
        seen.add(key)
        try:
            pred = np.asarray(r["prediction"], dtype=float)
            prob = np.asarray(r["probabilities"], dtype=float)
        except (TypeError, ValueError):
            raise CapsprepError(f"{where}: prediction and probabilities must be numbers") from None
        if pred.ndim != 3 or pred.shape[1:] != (future_steps, 2) or not 1 <= pred.shape[0] <= MAX_MODES:
            raise CapsprepError(f"{where}: prediction has shape {pred.shape}, want [K <= {MAX_MODES}, "
                                f"{future_steps}, 2]")
        if prob.shape != (pred.shape[0],):
            raise CapsprepError(f"{where}: {prob.size} probabilities for {pred.shape[0]} modes")
        if not (np.isfinite(pred).all() and np.isfinite(prob).all()):
            raise CapsprepError(f"{where} has non-finite values")
        if (prob < 0).any() or abs(prob.sum() - 1.0) > 1e-3:
            raise CapsprepError(f"{where}: probabilities must be >= 0 and sum to 1 (sum {prob.sum():.4f})")


def metrics_path(submission: Path) -> Path:
    """Beside the submission, named as the devkit's own script names it."""
    return submission.with_name(submission.name.removesuffix(".json") + "_metrics.json")


def read_submission(submission: Path) -> list:
    return door.read_json(Path(submission), "submission", ": write one with `capstrain predict`")


class Scorer:
    """The devkit's helper, split entries and metric config, set up once for any number of submissions.

    The OffRoadRate metric rasterises every map when the config loads (seconds, ~3 GB on real maps),
    and the tables take seconds to load: both wait for the first submission that passes its checks,
    so that a bad file is refused in milliseconds."""

    def __init__(self, dataroot, version: str, split: str):
        from capsprep.pipeline.splits import check_split

        check_split(version, split)
        door.check_dataroot(dataroot, version)
        self.dataroot, self.version = dataroot, version
        self.entries = door.challenge_entries(split, dataroot)
        self.allowed = {tuple(e.split("_")) for e in self.entries}
        self.future_steps = int(_config_json()["seconds"] * 2)  # 2 Hz annotations
        self._helper = self._config = None
        self.setup_s = 0.0

    def _devkit(self):
        """(helper, config), loaded once: the tables, then the metrics (which rasterise the maps)."""
        if self._config is None:
            from nuscenes.eval.prediction.config import load_prediction_config
            from nuscenes.prediction import PredictHelper

            t0 = time.perf_counter()
            self._helper = PredictHelper(door.open_nuscenes(self.dataroot, self.version))
            self._config = load_prediction_config(self._helper, CONFIG)
            self.setup_s = time.perf_counter() - t0
        return self._helper, self._config

    def score(self, submission: Path) -> dict:
        """Check and score one submission; its metrics JSON is written beside it."""
        from nuscenes.eval.prediction.compute_metrics import compute_metrics

        records = read_submission(submission)
        check_submission(records, self.allowed, self.future_steps)
        helper, config = self._devkit()
        t1 = time.perf_counter()
        results = compute_metrics(records, helper, config)
        out = metrics_path(Path(submission))
        write_text(out, json.dumps(results, indent=2))
        return {"results": results, "path": out, "n": len(records), "entries": len(self.entries),
                "setup_s": self.setup_s, "score_s": time.perf_counter() - t1}


def _config_json() -> dict:
    """The challenge config as the devkit ships it (read without building its metrics)."""
    import nuscenes.eval.prediction as prediction

    return json.loads((Path(prediction.__file__).parent / "configs" / CONFIG).read_text())


def run_metrics(dataroot, version: str, submission: Path, split: str) -> dict:
    return Scorer(dataroot, version, split).score(submission)


def metrics_table(results: dict) -> list[tuple[str, float]]:
    """(label, value) rows, e.g. ('MinADE_5', 1.23), from compute_metrics' nested result."""
    rows = []
    for name, label, ks in TABLE:
        values = next(iter(results.get(name, {"": []}).values()))
        rows += [(label.format(k), float(v)) for k, v in zip(ks, values)]
    return rows
