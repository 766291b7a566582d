"""`capsprep baselines`: the devkit's physics baselines on every sample of a rendered split.

They run here, in the pipeline, so that the trainer can compare against them without the devkit.
"""

from __future__ import annotations

import gc
import time

import numpy as np

from capsprep.pipeline.devkit import door
from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.progress import bar as progress_bar
from capsprep.pipeline.splits import check_split
from capsprep.pipeline.store import dataset, layout, location, parquet
from capsprep.pipeline.store.readers import BASELINE_MODELS, open_store, read_rows


def _predict(model, name: str, entry: str) -> np.ndarray:
    """The devkit model's [F, 2] prediction for one entry. The devkit walks the annotations' prev / next pointers
    where tracks sorts them by time: where the two disagree (a table edited by hand, a pointer cut), the devkit
    fails deep inside or predicts NaN, and the tables are what is wrong: one line naming the entry."""
    try:
        pred = np.asarray(model(entry).prediction[0], float)
    except (AssertionError, KeyError, ValueError, IndexError, TypeError, ZeroDivisionError) as e:
        raise CapsprepError(f"the devkit's {name} fails on {entry} ({type(e).__name__}: {str(e)[:80]}): its "
                            f"annotations' prev / next pointers or timestamps disagree with their order in time; "
                            f"fix the tables") from None
    if not np.isfinite(pred).all():
        raise CapsprepError(f"the devkit's {name} predicts non-finite positions for {entry}: its annotations' "
                            f"prev / next pointers or timestamps disagree with their order in time; fix the tables")
    return pred


def run_baselines(dataroot, version: str, out, split: str, overwrite: bool = False) -> dict:
    from nuscenes.prediction import PredictHelper
    from nuscenes.prediction.models.physics import ConstantVelocityHeading, PhysicsOracle


    t0 = time.perf_counter()
    check_split(version, split)
    grp, index = open_store(out, split)
    dataset.claim(out, dataroot, version)
    path = layout.table(out, "baselines", split)
    store_id = grp.attrs["store_id"]
    meta = parquet.read_meta(path) if location.is_file(path) else None
    if meta and meta.get("store_id") == store_id and not overwrite:
        return {"split": split, "written": None, "path": path, "elapsed": time.perf_counter() - t0}
    with door.reading_tables(dataroot, version):
        helper = PredictHelper(door.open_nuscenes(dataroot, version))
    gc.freeze()  # the helper's own indexes, like the tables (door.open_nuscenes): alive for the whole stage
    sec = grp.attrs["dims"]["F"] / 2.0
    models = {"const_vel_heading": ConstantVelocityHeading(sec, helper), "physics_oracle": PhysicsOracle(sec, helper)}
    origin = read_rows(grp, "origin", 0, len(index))[:, :2]
    preds = {m: np.zeros((len(index), grp.attrs["dims"]["F"], 2)) for m in BASELINE_MODELS}
    with progress_bar(len(index), f"baselines {split}", "sample") as tick:
        for k, entry in enumerate(index.entry):
            for name, model in models.items():
                preds[name][k] = _predict(model, name, entry) - origin[k]
            tick.update()
    parquet.write_table(path, "baselines", {"F": grp.attrs["dims"]["F"]},
                        {"entry": index.entry.tolist(), "row": index.row.to_numpy(), **preds},
                        {"stage": "baselines", "split": split, "store_id": store_id})
    return {"split": split, "written": len(index), "path": path, "elapsed": time.perf_counter() - t0}


