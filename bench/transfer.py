"""Learning a new place from little data: pretrain on some places, then learn others from 10 %, 25 % and 100 % of
their training data, three ways (issue 37's protocol).

The dataroot's locations are split in two groups (default: the two largest places pretrain, the other two are
new). Each group becomes a dataroot of its own (the tables linked, the challenge's scene list cut to the group's
scenes) and its own OUT, so that the two are two stores as two datasets would be: each with its own
standardisation statistics. Then, for the map model and its states-only twin (the chosen quick recipe at the
ablation's budget, `bench.ablate`'s runner), on the new places' val:

- scratch: trained on the new places' share only;
- fine-tuned: the same, from the pretrained run's weights (`--init-from`);
- joint: the new places' share and the pretraining store at once (`--also-train`);
- encoder from crops (`--crops N`, the map model only): the same as scratch, its map encoder first pretrained on
  N map crops of every place's map, with no trajectory (`capsprep crops`, `capstrain pretrain-map`, one
  pretraining per seed), then `--init-from` it with `--init-parts encoder`. Its states-only twin is scratch's;
- fine-tuned, encoder only (`--encoder-only`, the map model only): scratch, its map encoder from the pretrained
  run's (`--init-parts encoder`): what the crops' encoder is measured against. Its states-only twin is scratch's;
- fine-tuned, lr LR (`--finetune-lr LR`): fine-tuned at another learning rate, both models;
- scratch, map dropout D (`--dropouts D,...`, the map model only): scratch with another map dropout than the
  recipe's 0.5. Its states-only twin is scratch's;
- fine-tuned, kept standardisation (`--keep-standardisation`): fine-tuned with the pretrained run's statistics
  instead of the new share's, both models;
- fine-tuned, z floor F (`--z-floor F`, the map model only): pretrained and fine-tuned with `--z-floor F`. Its
  states-only twin is fine-tuned's.

`--pretrain-out` pretrains on an OUT of one's own instead (the embedded data's, say) and the dataroot's locations
are all new. A finished run is skipped, so a rerun resumes.

    python -m bench.transfer --dataroot $D/interaction-dev --work /tmp/transfer --seeds 0,1
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import click

from bench.ablate import CHOSEN, flags, run_variant
from bench.layers import SPLITS, capsprep

FRACTIONS = (0.1, 0.25, 1.0)
ROUTES = ("scratch", "fine-tuned", "joint", "encoder from crops")  # then the optional routes, as asked for


def locations(dataroot: Path, version: str) -> dict[str, str]:
    """scene name -> its log's location, from the tables themselves (no devkit: the whole set loads in seconds)."""
    tables = dataroot / version
    logs = {r["token"]: r["location"] for r in json.loads((tables / "log.json").read_text())}
    return {r["name"]: logs[r["log_token"]] for r in json.loads((tables / "scene.json").read_text())}


def group_root(dataroot: Path, version: str, places: tuple[str, ...], dest: Path) -> Path:
    """A dataroot whose challenge split holds only the scenes of `places`: every table and map linked, the
    challenge's scene list written anew (the devkit reads the split from it)."""
    if (dest / "GROUP.json").is_file():
        return dest
    where = locations(dataroot, version)
    dest.mkdir(parents=True, exist_ok=True)
    for item in dataroot.iterdir():
        if item.name != "maps":
            (dest / item.name).symlink_to(item.resolve())
    (dest / "maps").mkdir(exist_ok=True)
    for item in (dataroot / "maps").iterdir():
        if item.name != "prediction":
            (dest / "maps" / item.name).symlink_to(item.resolve())
    scenes = json.loads((dataroot / "maps" / "prediction" / "prediction_scenes.json").read_text())
    kept = {name: toks for name, toks in scenes.items() if where.get(name) in places}
    (dest / "maps" / "prediction").mkdir(exist_ok=True)
    (dest / "maps" / "prediction" / "prediction_scenes.json").write_text(json.dumps(kept))
    (dest / "GROUP.json").write_text(json.dumps({"places": list(places), "scenes": len(kept)}))
    return dest


def preprocess(root: Path, version: str, out: Path) -> Path:
    for stage in ("tracks", "states", "render"):
        for split in SPLITS:
            capsprep(stage, "--split", split, "--dataroot", str(root), "--version", version, "--out", str(out))
    capsprep("baselines", "--split", "val", "--dataroot", str(root), "--version", version, "--out", str(out))
    return out


def jobs(pre_out: Path, runs: Path, seed: int, crops: bool = False, finetune_lr: str = "",
         dropouts: tuple[str, ...] = (), encoder_only: bool = False, keep_standardisation: bool = False,
         z_floor: str = "") -> dict:
    """(route, fraction, model) -> (run dir, fit flags), for one seed; the pretraining runs under (pretrain, 1, m).
    With `crops`, the map model's route from the encoder pretrained on map crops (`crops_run`) too; with
    `finetune_lr`, fine-tuning at that lr; with `dropouts`, the map model from scratch at each map dropout."""
    base = flags(CHOSEN)
    out = {}
    for model in ("map", "states"):
        m = ("--model", "states") if model == "states" else ()
        pre = runs / f"pretrain-{model}-s{seed}"
        out["pretrain", 1.0, model] = (pre, (*m, *base))
        floor = ("--z-floor", z_floor)
        pre_floor = runs / f"pretrain-zfloor{z_floor}-{model}-s{seed}"
        if z_floor and model == "map":
            out["pretrain", 1.0, f"{model}, z floor"] = (pre_floor, (*base, *floor))
        for f in FRACTIONS:
            share = ("--train-fraction", str(f))
            out["scratch", f, model] = (runs / f"scratch-{model}-f{f}-s{seed}", (*m, *base, *share))
            out["fine-tuned", f, model] = (runs / f"finetuned-{model}-f{f}-s{seed}",
                                           (*m, *base, *share, "--init-from", str(pre)))
            out["joint", f, model] = (runs / f"joint-{model}-f{f}-s{seed}",
                                      (*m, *base, *share, "--also-train", f"{pre_out}:train"))
            if crops and model == "map":
                out["encoder from crops", f, model] = (runs / f"crops-{model}-f{f}-s{seed}", (
                    *base, *share, "--init-from", str(crops_run(runs, seed)), "--init-parts", "encoder"))
            if encoder_only and model == "map":
                out["fine-tuned, encoder only", f, model] = (runs / f"finetuned-encoder-{model}-f{f}-s{seed}", (
                    *base, *share, "--init-from", str(pre), "--init-parts", "encoder"))
            if finetune_lr:
                out[f"fine-tuned, lr {finetune_lr}", f, model] = (
                    runs / f"finetuned-lr{finetune_lr}-{model}-f{f}-s{seed}",
                    (*m, *base, *share, "--init-from", str(pre), "--lr", finetune_lr))
            if keep_standardisation:
                out["fine-tuned, kept standardisation", f, model] = (
                    runs / f"finetuned-kept-{model}-f{f}-s{seed}",
                    (*m, *base, *share, "--init-from", str(pre), "--keep-standardisation"))
            if z_floor and model == "map":
                out[f"fine-tuned, z floor {z_floor}", f, model] = (
                    runs / f"finetuned-zfloor{z_floor}-{model}-f{f}-s{seed}",
                    (*base, *share, *floor, "--init-from", str(pre_floor)))
            for d in dropouts if model == "map" else ():
                out[f"scratch, map dropout {d}", f, model] = (runs / f"scratch-dropout{d}-{model}-f{f}-s{seed}",
                                                               (*base, *share, "--map-dropout", d))
    return out


def crops_run(runs: Path, seed: int) -> Path:
    return runs / f"pretrain-crops-s{seed}"


def pretrain_on_crops(root: Path, version: str, out: Path, runs: Path, n: int, epochs: int, seed: int) -> None:
    """The map encoder of `seed`, pretrained on `n` crops of every map of `root` (skipped once it has its best.pt;
    the crops are the same for every seed)."""
    run = crops_run(runs, seed)
    if (run / "best.pt").is_file():
        return
    capsprep("crops", "--dataroot", str(root), "--version", version, "--out", str(out), "--crops", str(n))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    run.parent.mkdir(parents=True, exist_ok=True)
    with open(run.parent / f"{run.name}.log", "a") as f:
        subprocess.run([str(Path(sys.executable).parent / "capstrain"), "pretrain-map", "--crops", str(out),
                        "--run-dir", str(run), "--epochs", str(epochs), "--batch-size", "32", "--seed", str(seed)],
                       stdout=f, stderr=subprocess.STDOUT, env=env, check=True)


def twin(route: str) -> str:
    """The route whose states-only run a map-only route is compared with: what it changes in the map model alone
    (its z's floor) leaves fine-tuning's states run as it is; the rest start the map model as scratch does."""
    return "fine-tuned" if route.startswith("fine-tuned, z floor") else "scratch"


def table(results: dict, seeds: list[int]) -> str:
    """One line per route and share: the map model and states only at 1 s and 6 s (mean over seeds), the map's
    gain, and each route's ADE@6s against scratch's at the same share."""
    def mean(key, metric, i):
        vals = [results[s][key][metric][i] for s in seeds if key in results.get(s, {})]
        return sum(vals) / len(vals) if vals else float("nan")

    lines = ["| share of the new places' train | route | seeds | map ADE/FDE 1 s | map ADE/FDE 6 s | per seed map "
             "ADE@6s | states ADE/FDE 6 s | map gain FDE@6s | map ADE@6s vs scratch | CV ADE/FDE 6 s |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    routes = [*ROUTES, *dict.fromkeys(k[0] for r in results.values() for k in r
                                       if isinstance(k, tuple) and k[0] not in ROUTES)]
    for f in FRACTIONS:
        for route in routes:
            mk, sk = (route, f, "map"), (route, f, "states")
            n = sum(mk in results.get(s, {}) for s in seeds)
            if not n:
                continue
            per = ", ".join(f"{results[s][mk]['ade'][5]:.2f}" for s in seeds if mk in results.get(s, {}))
            if not any(sk in results.get(s, {}) for s in seeds):  # a route of the map model's alone
                sk = (twin(route), f, "states")
            gain = 1 - mean(mk, "fde", 5) / mean(sk, "fde", 5)
            vs = mean(mk, "ade", 5) / mean(("scratch", f, "map"), "ade", 5) - 1
            cv = next(results[s]["cv"][f] for s in seeds if f in results.get(s, {}).get("cv", {}))
            lines.append(f"| {f:.0%} | {route} | {n} | {mean(mk, 'ade', 0):.2f}/{mean(mk, 'fde', 0):.2f} | "
                         f"{mean(mk, 'ade', 5):.2f}/{mean(mk, 'fde', 5):.2f} | {per} | {mean(sk, 'ade', 5):.2f}/"
                         f"{mean(sk, 'fde', 5):.2f} | {100 * gain:+.1f} % | {100 * vs:+.1f} % | "
                         f"{cv['ade'][5]:.2f}/{cv['fde'][5]:.2f} |")
    return "\n".join(lines)


@click.command()
@click.option("--dataroot", type=click.Path(path_type=Path, exists=True), required=True)
@click.option("--version", default="v1.0-trainval", show_default=True)
@click.option("--work", type=click.Path(path_type=Path), required=True, help="A new folder of this bench's own.")
@click.option("--pretrain-places", default="boston-seaport,singapore-queenstown", show_default=True)
@click.option("--pretrain-out", type=click.Path(path_type=Path, exists=True), default=None,
              help="Pretrain on this OUT (e.g. the embedded data's) instead; the dataroot's places are all new.")
@click.option("--epochs", type=int, default=4, show_default=True)
@click.option("--milestones", default="3", show_default=True)
@click.option("--seeds", default="0,1", show_default=True)
@click.option("--parallel", type=int, default=2, show_default=True)
@click.option("--fractions", default=",".join(map(str, FRACTIONS)), show_default=True,
              help="The shares of the new places' train to run (the table shows whatever has finished).")
@click.option("--crops", type=int, default=0, show_default=True,
              help="Also the route from a map encoder pretrained on this many crops of every place's map (0: not).")
@click.option("--crops-epochs", type=int, default=3, show_default=True)
@click.option("--finetune-lr", default="", help="Also fine-tune at this learning rate (e.g. 1e-4), both models.")
@click.option("--dropouts", default="", help="Also the map model from scratch at these map dropouts (e.g. 0.25,0.75).")
@click.option("--encoder-only", is_flag=True, help="Also the map model with only its encoder from the pretrained run.")
@click.option("--keep-standardisation", is_flag=True, help="Also fine-tune with the pretrained run's statistics.")
@click.option("--z-floor", default="", help="Also pretrain and fine-tune the map model at this --z-floor (e.g. 0.01).")
def main(dataroot: Path, version: str, work: Path, pretrain_places: str, pretrain_out: Path | None, epochs: int,
         milestones: str, seeds: str, parallel: int, fractions: str, crops: int, crops_epochs: int, finetune_lr: str,
         dropouts: str, encoder_only: bool, keep_standardisation: bool, z_floor: str) -> None:
    shares = {float(f) for f in fractions.split(",")}
    work.mkdir(parents=True, exist_ok=True)
    places = sorted(set(locations(dataroot, version).values()))
    pre_places = tuple(p for p in pretrain_places.split(",") if p) if pretrain_out is None else ()
    new_places = tuple(p for p in places if p not in pre_places)
    if pretrain_out is None:
        pre_out = preprocess(group_root(dataroot, version, pre_places, work / "roots" / "pretrain"), version,
                             work / "out-pretrain")
    else:
        pre_out = pretrain_out.resolve()
    new_out = preprocess(group_root(dataroot, version, new_places, work / "roots" / "new"), version, work / "out-new")
    bin_dir, budget = Path(sys.executable).parent, ("--epochs", str(epochs), "--milestones", milestones)
    seed_list = [int(s) for s in seeds.split(",")]
    results: dict = {}
    for seed in seed_list:  # the pretraining runs first: the fine-tuned ones start from them
        every = jobs(pre_out, work / "runs", seed, crops=crops > 0, finetune_lr=finetune_lr,
                     dropouts=tuple(d for d in dropouts.split(",") if d), encoder_only=encoder_only,
                     keep_standardisation=keep_standardisation, z_floor=z_floor)
        todo = {k: v for k, v in every.items() if k[0] == "pretrain" or k[1] in shares}
        with ThreadPoolExecutor(parallel) as pool:
            # the pretrained runs are only started from: never scored (a --pretrain-out may have no baselines)
            pre = [pool.submit(run_variant, bin_dir, d, fl, budget, seed, pre_out, evaluate=False)
                   for k, (d, fl) in todo.items() if k[0] == "pretrain"]
            if crops:  # every place's map: the dataroot's own maps folder
                pre.append(pool.submit(pretrain_on_crops, dataroot, version, work / "out-crops", work / "runs",
                                       crops, crops_epochs, seed))
            for f in pre:
                f.result()
            for f in [pool.submit(run_variant, bin_dir, d, fl, budget, seed, new_out)
                      for k, (d, fl) in todo.items() if k[0] != "pretrain"]:
                f.result()
        # every finished run, of this call's shares or an earlier call's
        done = {k: json.loads((d / "results.json").read_text()) for k, (d, _) in every.items()
                if k[0] != "pretrain" and (d / "results.json").is_file()}
        results[seed] = {k: _model_row(r) for k, r in done.items()}
        results[seed]["cv"] = {k[1]: r["const_vel_heading"] for k, r in done.items()
                               if k[0] == "scratch" and k[2] == "map"}
    where = (f"pretrained on {pretrain_out}" if pretrain_out else f"pretrained on {', '.join(pre_places)}")
    text = (f"Transfer to {', '.join(new_places)} ({where}); the chosen quick recipe at {epochs} epochs (milestones "
            f"{milestones}), seeds {seeds}, scored on the new places' val\n\n{table(results, seed_list)}\n")
    (work / "transfer.md").write_text(text)
    (work / "transfer.json").write_text(json.dumps(
        {str(s): {(k if k == "cv" else "|".join(map(str, k))): v for k, v in r.items()} for s, r in results.items()},
        indent=1, default=str))
    print(text)


def _model_row(r: dict) -> dict:
    key = next(k for k in r if k not in ("const_vel_heading", "physics_oracle"))
    return r[key]


if __name__ == "__main__":
    main()
