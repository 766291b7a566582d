"""Evaluation on `val`: the capsule model beside the devkit's physics baselines, on the same samples."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from capsprep.pipeline.config import StatesConfig
from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.geometry import to_agent
from capsprep.pipeline.layers import composite
from capsprep.pipeline.store import advice
from capsprep.pipeline.store.atomic import write_text
from capsprep.pipeline.store.location import save_figure
from capsprep.pipeline.store.readers import open_at, read_baselines
from capsprep.train.data.selection import check_report_split, dataset_splits, run_record
from capsprep.train.data.stream import ShardStream, load_split
from capsprep.train.engine import device as devices
from capsprep.train.engine.checkpoint import load_model
from capsprep.train.engine.inference import predict, predict_modes, targets_of
from capsprep.train.metrics import ade_fde
from capsprep.train.models.registry import check_layers, reads_images, store_of

NAMES = {"capsule": "Capsule (ours)", "states": "States only (no map)", "resnet50": "ResNet-50 encoder",
         "mtp": "MTP (devkit)", "covernet": "CoverNet (devkit)", "const_vel_heading": "Const. vel. & heading",
         "physics_oracle": "Physics oracle"}


def model_key(cfg) -> str:
    return cfg.model.name


def run_predictions(out, run_dir, split: str | None = None, checkpoint: str = "best.pt", batch_size: int = 64,
                    modes: bool = False, min_ade: bool = False, allow_changed_stores: bool = False,
                    device: str = "auto"):
    """(split, data, cfg, rows, predictions) of a run's model on `split` (default: the version's test
    split), after checking that the run may report on it and was standardised like it. Predictions
    are [N, tau, 2] (the most likely mode), or with `modes` (trajectories [N, K, tau, 2], probabilities [N, K]),
    and with `min_ade` too each row's ADE@6s of its closest mode over all modes: (trajectories, probabilities, best).
    A run whose training or selection store was rendered again since is refused unless `allow_changed_stores`.
    The model runs on `device` (`device.resolve`: the GPU when there is one)."""
    run_dir = Path(run_dir)
    dev = devices.resolve(device)
    split = split or dataset_splits(out).test
    record = run_record(run_dir)
    check_report_split(split, record)
    opened = {}

    def layers_first(model, cfg) -> None:  # a store of other layers cannot be used at all, allowed or not
        opened["data"] = check_layers(model, load_split(out, split, cfg.include_flagged, store_of(cfg.model)),
                                      cfg.model)

    model, cfg = load_model(run_dir / checkpoint, out, allow_changed_stores, check=layers_first)
    model.to(dev)
    data = opened["data"]
    stream = ShardStream(standardised_as(data, record), buffer=0, shuffle=False, images=reads_images(cfg.model))
    workers = devices.default_workers(dev)
    if modes:
        rows, *preds = predict_modes(model, stream, batch_size, workers, min_ade=min_ade, device=dev)
        return split, data, cfg, rows, tuple(preds)
    rows, pred = predict(model, stream, batch_size, workers, dev)
    return split, data, cfg, rows, pred


def standardised_as(data, record: dict):
    """The split as the run's model reads it: its states standardised with the statistics the run trained with
    (the store's, which must then be the ones the run's training store had; or, for a run that kept another
    run's (--keep-standardisation), those written in its splits.json)."""
    trained_on = record.get("stats")
    if trained_on and "mean" in trained_on:
        mean, std = StatesConfig().checked(trained_on["mean"], trained_on.get("std"), "the run's splits.json")
        return dataclasses.replace(data, stats_mean=mean, stats_std=std)
    split = data.attrs.get("split", "this split")
    if trained_on and {k: data.attrs["stats"].get(k) for k in trained_on} != trained_on:
        redo = advice.capsprep("states", split=split, stats_split=trained_on["computed_on"], out=data.out,
                               overwrite=True)
        raise CapsprepError(f"{split} is standardised with the statistics of {data.attrs['stats'].get('computed_on')}, "
                            f"the model with those of {trained_on['computed_on']}: rerun `{redo}` and render it again")
    return data


def evaluate(out, run_dir, split: str | None = None, checkpoint: str = "best.pt", batch_size: int = 64,
             compare: tuple = (), allow_changed_stores: bool = False, device: str = "auto") -> dict:
    """The run's model on `split` (default: the version's test split), beside other runs (`compare`,
    e.g. the states-only one) and the devkit's physics baselines, all on exactly the same samples. Each
    network's entry in results.json names the device it ran on."""
    run_dir = Path(run_dir)
    dev = devices.resolve(device)
    split, data, cfg, rows, pred = run_predictions(out, run_dir, split, checkpoint, batch_size,
                                                   allow_changed_stores=allow_changed_stores, device=str(dev))
    true = targets_of(data, rows)
    base = read_baselines(out, split, data.attrs["store_id"])
    preds = {model_key(cfg): pred}
    for other in compare:
        m, c = load_model(Path(other) / checkpoint, out, allow_changed_stores)
        check_report_split(split, run_record(other))
        if c.include_flagged != cfg.include_flagged:
            raise CapsprepError(f"{other} was trained with include_flagged={c.include_flagged}, {run_dir} with "
                                f"{cfg.include_flagged}: they would be scored on different samples")
        key = model_key(c) if model_key(c) not in preds else Path(other).name
        # the same samples, standardised as that run trained, read as its layers
        stream = ShardStream(standardised_as(check_layers(m, data, c.model), run_record(other)), buffer=0,
                             shuffle=False)
        preds[key] = predict(m.to(dev), stream, batch_size, devices.default_workers(dev), dev)[1]
    networks = set(preds)
    preds.update({m: p[rows] for m, p in base.items()})
    results = {}
    for name, p in preds.items():
        ade, fde = ade_fde(p, true)
        results[name] = {"ade": [round(float(x), 4) for x in ade], "fde": [round(float(x), 4) for x in fde],
                         "n": int(len(rows)), "split": split, **({"device": str(dev)} if name in networks else {})}
    write_text(run_dir / "results.json", json.dumps(results, indent=2))
    table = results_table(results, split, cfg)
    states_key = next((k for k in preds if k != model_key(cfg) and k.startswith("states")), None)
    table += "\n\n" + yardstick_line(results, model_key(cfg), states_key)
    write_text(run_dir / "results.md", table + "\n")
    plot_horizons(results, run_dir / "ade_fde.png")
    plot_trajectories(data, rows, preds, true, run_dir / "trajectories.png")
    return {"results": results, "table": table, "rows": rows}


def _horizons(results: dict) -> tuple[int, ...]:
    """The whole seconds scored: as many as the results hold (1..6 s for the challenge's 6 s future)."""
    return tuple(range(1, len(next(iter(results.values()))["ade"]) + 1))


def results_table(results: dict, split: str, cfg) -> str:
    hs = _horizons(results)
    head = "| model | " + " | ".join(f"{t} s" for t in hs) + " |"
    lines = [f"ADE/FDE (m) on {split}, {next(iter(results.values()))['n']} samples "
             f"(profile {cfg.profile}, maps of {cfg.model.maps_of} steps)", "", head,
             "|---|" + "---|" * len(hs)]
    for name, r in results.items():
        cells = " | ".join(f"{a:.2f}/{f:.2f}" for a, f in zip(r["ade"], r["fde"]))
        lines.append(f"| {NAMES.get(name, name)} | {cells} |")
    return "\n".join(lines)


def yardstick(results: dict, model: str, states: str | None = None) -> dict:
    """How `model` stands against the devkit's baselines on the same samples: ADE / FDE at 6 s over
    constant velocity and over the physics oracle, its worst ADE ratio to constant velocity over
    the horizons (> 1: it loses to CV somewhere), and with a states-only run the map's gain in
    FDE@6s (1 - model / states: > 0 when the map pays)."""
    m, cv, oracle = results[model], results["const_vel_heading"], results["physics_oracle"]
    out = {"ade6_cv": m["ade"][-1] / cv["ade"][-1], "fde6_cv": m["fde"][-1] / cv["fde"][-1],
           "ade6_oracle": m["ade"][-1] / oracle["ade"][-1], "fde6_oracle": m["fde"][-1] / oracle["fde"][-1],
           "worst_ade_cv": max(a / c for a, c in zip(m["ade"], cv["ade"]))}
    if states is not None and states in results:
        out["map_gain_fde6"] = 1.0 - m["fde"][-1] / results[states]["fde"][-1]
    return out


def yardstick_line(results: dict, model: str, states: str | None = None) -> str:
    y, h = yardstick(results, model, states), _horizons(results)[-1]  # the keys say 6 s: the challenge's future
    line = (f"{NAMES.get(model, model)} at {h} s: ADE {y['ade6_cv']:.2f} / FDE {y['fde6_cv']:.2f} of constant "
            f"velocity, ADE {y['ade6_oracle']:.2f} / FDE {y['fde6_oracle']:.2f} of the physics oracle; "
            f"worst ADE ratio to constant velocity over 1-{h} s {y['worst_ade_cv']:.2f}")
    if "map_gain_fde6" in y:
        line += f"; the map's gain over {NAMES.get(states, states)}, FDE@{h}s: {100 * y['map_gain_fde6']:+.1f} %"
    return line


def plot_horizons(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    for name, r in results.items():
        for ax, key in zip(axes, ("ade", "fde")):
            ax.plot(_horizons(results), r[key], "o-", label=NAMES.get(name, name))
    for ax, key in zip(axes, ("ADE", "FDE")):
        ax.set_xlabel("horizon (s)"), ax.set_ylabel(f"{key} (m)"), ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)


def _raster_panel(ax, grp, data, row: int, curves, colours) -> None:
    """One sample's devkit raster (agent at (meters_ahead, meters_left) px-scaled, heading up) with its futures."""
    cfg = data.attrs["config"]
    res = cfg["resolution"]
    ax.imshow(grp["raster"][row].transpose(1, 2, 0))
    r0, c0 = cfg["meters_ahead"] / res, cfg["meters_left"] / res
    yaw = grp["origin"][row][2]
    for name, p in curves:
        xy = np.vstack([[0, 0], to_agent(p[None], np.array([yaw]))[0]])
        ax.plot(c0 + xy[:, 0] / res, r0 - xy[:, 1] / res, "-", color="lime" if name == "true" else
                colours.get(name, "y"), lw=1.5 if name == "true" else 1,
                label=NAMES.get(name, name) if name != "true" else "true")
    ax.set_xticks([]), ax.set_yticks([])


def plot_trajectories(data, rows: np.ndarray, preds: dict, true: np.ndarray, path: Path, k: int = 6) -> None:
    """A few predicted-vs-true futures over the current step's map chunk (picked deterministically)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grp = open_at(data.path)
    dist = np.linalg.norm(true[:, -1], axis=1)
    pick = np.argsort(dist)[np.linspace(len(dist) // 3, len(dist) - 1, k).astype(int)]  # mostly moving cars
    fig, axes = plt.subplots(1, k, figsize=(2.6 * k, 2.9))
    colours = {"capsule": "r", "states": "orange", "const_vel_heading": "c", "physics_oracle": "m"}
    for ax, i in zip(axes, pick):
        curves = (("true", true[i]), *((n, preds[n][i]) for n in preds))
        if data.source == "raster":  # the devkit's image, heading up: draw in its agent frame
            _raster_panel(ax, grp, data, int(rows[i]), curves, colours)
            continue
        img = grp["layers"][int(rows[i])][-1]
        ppm = data.attrs["out_px"] / (2 * data.attrs["extent_m"])
        ax.set_facecolor("black")  # outside the 20 m chunk: unknown map, not empty road
        ax.imshow(composite(img, data.attrs["layer_names"]))
        c = img.shape[-1] / 2 - 0.5
        # 6 s can leave the 20 m chunk: draw in metres-scaled pixels and let it run off.
        for name, p in curves:
            xy = np.vstack([[0, 0], p])
            ax.plot(c + xy[:, 0] * ppm, c - xy[:, 1] * ppm, "-",
                    color="lime" if name == "true" else colours.get(name, "y"), lw=1.5 if name == "true" else 1,
                    label=NAMES.get(name, name) if name != "true" else "true")
        lim = max(np.abs(true[i]).max() * ppm + 4, c + 1)
        ax.set_xlim(c - lim, c + lim), ax.set_ylim(c + lim, c - lim)
        ax.set_xticks([]), ax.set_yticks([])
    axes[0].legend(fontsize=6, loc="lower left")
    fig.tight_layout()
    save_figure(fig, path)
