"""`capstrain`: fit, eval and summary of the paper's Capsule Network on capsprep's stores."""

from __future__ import annotations

import contextlib
import dataclasses
from pathlib import Path

import click

from capsprep import __version__
from capsprep.pipeline import layers as maplayers
from capsprep.pipeline.config import DEFAULT_DATAROOT, DEFAULT_OUT, DEFAULT_VERSION
from capsprep.pipeline.errors import run_cli
from capsprep.pipeline.options import one_split, options, values
from capsprep.pipeline.store import location
from capsprep.train.config import PROFILES, ModelConfig, PretrainMapConfig, RuntimeConfig, TablesConfig, TrainConfig
from capsprep.train.models.registry import store_of, uses_trajectory_set

out_option = click.option("--out", type=location.click_type(), default=DEFAULT_OUT, show_default=True,
                          help="capsprep's processed outputs: a folder or an object store URL (env CAPSPREP_OUT).")
run_option = click.option("--run-dir", type=location.click_type(), default=Path("runs/quick"), show_default=True,
                          help="Where checkpoints, metrics and results go: a folder, or an object store URL "
                               "(mirrored under CAPSPREP_CACHE, each file put whole).")


runs_dir_option = click.option("--runs-dir", type=location.folder_type(), default=Path("runs/tables"),
                               show_default=True, help="`capstrain tables`' run folders, one per row.")
tables_dir_option = click.option("--tables-dir", type=location.folder_type(), default=Path("tables"), show_default=True,
                                 help="Where table1.md / .json, cross_map.*, low_data.*, table1.png and "
                                      "challenge.* go.")
allow_changed_option = click.option(
    "--allow-changed-stores", is_flag=True,
    help="Use a checkpoint on stores rendered again since its run read them (refused by default: its weights, "
         "statistics and selection describe the stores it was trained on).")


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, "-V", "--version", prog_name="capstrain")
def cli() -> None:
    """Train and evaluate the Capsule Network of Dulian & Murray on rendered shards."""


@cli.command()
@out_option
@run_option
@click.option("--profile", type=click.Choice(list(PROFILES)), default="quick", show_default=True,
              help="paper: Capsule_rho, 70 epochs, lr x0.1 at 5 and 20; "
                   "quick: a CPU demo (Capsule_1, 14 epochs, lr 1e-3); cpu: the tables' 4-epoch budget.")
@options(TrainConfig, "epochs", "batch_size", override=True)
@options(ModelConfig, "maps_of", "name", "routing", "z_norm", "prior", "frame", "modes", "decoder_init", "map_dropout",
         "z_floor", "epsilon", override=True)
@click.option("--trajectory-set", type=location.click_type(), default=None,
              help="covernet: a trajectory-set file instead (e.g. a published epsilon_*.pkl: a list of [12, 2]).")
@options(TrainConfig, "workers")
@options(TrainConfig, "max_train_samples", "max_val_samples", "train_fraction", "lr", "warmup_steps", "patience",
         "weight_decay",
         "milestones", "encoder_lr_scale", "train_split", "val_split", "augment", "augment_group", "layers",
         override=True)
@options(TrainConfig, "seed")
@options(TrainConfig, "init_from", "init_parts", "keep_standardisation", "also_train", override=True)
@options(RuntimeConfig, "device", "precision")
@click.option("--resume", is_flag=True, help="Continue the run in --run-dir exactly where it stopped.")
@allow_changed_option
def fit(out, run_dir, profile, trajectory_set, resume, allow_changed_stores, **given):
    """Train on the training split, validate each epoch, keep the best checkpoint by ADE@6s.

    Under `torchrun --nproc-per-node N $(which capstrain) fit ...` it trains with DistributedDataParallel
    (NCCL on GPUs, gloo on CPUs), the global batch and lr unchanged.

    The options change the profile's values (train/config.py, where each option is defined once)."""
    from capsprep.train.engine.distributed import from_env
    from capsprep.train.engine.fit import fit as run_fit
    from capsprep.train.engine.run_dir import synced

    cfg = PROFILES[profile]
    model_changes = values(ModelConfig, given, override=True)
    epsilon = model_changes.pop("epsilon", None)
    model = devkit_options(out, dataclasses.replace(cfg.model, **model_changes), epsilon, trajectory_set)
    changes = values(TrainConfig, given, override=True)  # workers and seed too: their defaults are never None
    if changes.get("augment") is None and store_of(model) == "raster":
        changes["augment"] = False  # the profiles' augmentation turns north-up chunks; the raster is heading-up
    if changes.get("init_from"):  # the file itself, whatever folder the command ran in
        from capsprep.train.engine.init_from import checkpoint_path

        changes["init_from"] = str(checkpoint_path(changes["init_from"]).resolve())
    cfg = dataclasses.replace(cfg, model=model, **changes)
    runtime = RuntimeConfig(**values(RuntimeConfig, given))
    world = from_env(runtime.device)  # an unusable --device is refused here, before the run dir is touched
    # Two fits into one run dir would interleave checkpoints; under torchrun rank 0 holds the lock (on a bucket,
    # of its mirror: two hosts' fits into one URL are not kept apart, docs/object-storage.md).
    with synced(run_dir, lock="fit" if world.main else None) as rd:  # the lock before a bucket's pull
        res = run_fit(out, rd.local, cfg, resume=resume, allow_changed_stores=allow_changed_stores,
                      after_epoch=rd.push, runtime=runtime)
    if world.main:
        click.echo(f"fit: best val ADE@{res.get('horizon_s', 6)}s {res['best_ade6']:.3f} m -> {run_dir}/best.pt")


def devkit_options(out: Path, model, epsilon: float | None, trajectory_set: Path | None):
    """CoverNet's trajectory set (its file, epsilon and size) into the model config; refused for other models."""
    if not uses_trajectory_set(model):
        if epsilon is not None or trajectory_set is not None:
            raise click.UsageError("--epsilon / --trajectory-set are CoverNet's: pass --model covernet")
        return model
    from capsprep.pipeline.store import layout
    from capsprep.pipeline.store.readers import load_set

    if (epsilon is None) == (trajectory_set is None):
        raise click.UsageError("--model covernet needs --epsilon E (a set from `capsprep trajectory-sets`) "
                               "or --trajectory-set PATH")
    path = location.as_out(trajectory_set) if trajectory_set is not None else layout.trajectory_set(out, epsilon)
    members = load_set(path, model.future_steps)
    return dataclasses.replace(model, trajectory_set=str(path if location.is_remote(path) else path.resolve()),
                               epsilon=epsilon or 0.0, modes=len(members))


@cli.command("pretrain-map")
@click.option("--out", "--crops", "crops", type=location.folder_type(), default=DEFAULT_OUT, show_default=True,
              help="The OUT that holds the crops store (`capsprep crops`), or the store itself (env CAPSPREP_OUT; "
                   "--crops is the same option's older name).")
@click.option("--run-dir", type=location.folder_type(), required=True,
              help="Where best.pt (the predictor, its encoder pretrained) and metrics.jsonl go: a new folder, or an "
                   "earlier pretrain-map's.")
@options(PretrainMapConfig, "profile", "epochs", "lr", "batch_size", "mask_ratio", "val_crops", "max_crops", "seed")
@options(RuntimeConfig, "device", "precision")
def pretrain_map_cmd(crops, run_dir, **given):
    """Pretrain the map encoder on map crops alone (a masked reconstruction); then
    `capstrain fit --init-from RUN_DIR --init-parts encoder` starts a run from it."""
    from capsprep.train.engine.pretrain_map import pretrain_map

    res = pretrain_map(crops, run_dir, PretrainMapConfig(**values(PretrainMapConfig, given)),
                       runtime=RuntimeConfig(**values(RuntimeConfig, given)))
    b = res["best"]
    click.echo(f"pretrain-map: {res['train_crops']} crops ({res['val_crops']} held out), best epoch {b['epoch']}: "
               f"held-out BCE {b['val_bce']:.4f} ({b['val_bce_vs_pixel_mean']:.2f}x the per-pixel mean's), "
               f"{res['elapsed']:.0f} s -> {res['path']}")


def _run_out(ctx: click.Context, out, local_run: Path):
    """The OUT a run trained on, which its splits.json records, where --out was not given on the command line; an
    --out given there that names other stores is refused in one line. A run made before the record: --out."""
    from capsprep.pipeline.errors import CapsprepError
    from capsprep.pipeline.store.readers import read_json

    path = Path(local_run) / "splits.json"
    recorded = read_json(path, "rerun `capstrain fit`").get("out") if path.is_file() else None
    if recorded is None:
        return out
    if not isinstance(recorded, str) or not recorded:
        raise CapsprepError(f"{path}: its out is {recorded!r}, not a folder or URL: rerun `capstrain fit`")
    if ctx.get_parameter_source("out") != click.core.ParameterSource.COMMANDLINE:
        return recorded

    def where(x):
        return str(x).rstrip("/") if location.is_remote(x) else str(Path(x).resolve())

    if where(out) != where(recorded):
        raise CapsprepError(f"--out {out}: this run trained on {recorded} (its splits.json); drop --out, or evaluate "
                            f"a run trained on {out}")
    return out


@cli.command("eval")
@out_option
@run_option
@one_split("Split to report on (any rendered one; default: the version's test split, val or mini_val).")
@click.option("--compare", "compare", multiple=True, type=location.click_type(),
              help="Another run to score on the same samples (repeatable), e.g. the states-only run.")
@allow_changed_option
@options(RuntimeConfig, "device")
@click.pass_context
def eval_cmd(ctx, out, run_dir, split, compare, allow_changed_stores, device):
    """ADE/FDE at each second of the future (1-6 s) on SPLIT beside other runs and the devkit's physics baselines;
    results.json + plots. The stores are the run's own (its splits.json), unless --out names them."""
    from capsprep.train.engine.run_dir import synced
    from capsprep.train.eval.report import evaluate

    with contextlib.ExitStack() as stack:
        rd = stack.enter_context(synced(run_dir))
        out = _run_out(ctx, out, rd.local)
        others = [stack.enter_context(synced(c, push=False)).local for c in compare]
        res = evaluate(out, rd.local, split, compare=others, allow_changed_stores=allow_changed_stores, device=device)
    click.echo(res["table"])
    click.echo(f"wrote {run_dir}/results.json, results.md, ade_fde.png, trajectories.png")


@cli.command("predict")
@out_option
@run_option
@one_split("Split to predict (default: the version's test split).")
@allow_changed_option
@options(RuntimeConfig, "device")
@click.pass_context
def predict_cmd(ctx, out, run_dir, split, allow_changed_stores, device):
    """Challenge submissions for SPLIT: RUN/predictions_SPLIT.json, and one per physics baseline. The stores are
    the run's own (its splits.json), unless --out names them."""
    from capsprep.train.engine.run_dir import synced
    from capsprep.train.eval.submission import run_predict

    with synced(run_dir) as rd:
        out = _run_out(ctx, out, rd.local)
        res = run_predict(out, rd.local, split, allow_changed_stores=allow_changed_stores, device=device)
    for name, path in res["paths"].items():
        click.echo(f"predict {res['split']}: {res['n']} samples, {name} -> {path}")
    from capsprep.pipeline.store import advice

    first = res["paths"][next(iter(res["paths"]))]
    click.echo(f"score one with `{advice.capsprep('metrics', submission=first, split=res['split'], out=out)}`")


@cli.command()
@click.option("--profile", type=click.Choice(list(PROFILES)), default="quick", show_default=True,
              help="The profile whose model to describe, as `capstrain fit --profile` trains it.")
@options(ModelConfig, "name", "maps_of", "routing", override=True)
@click.option("--health", is_flag=True,
              help="Also measure the map path on a real batch: capsule lengths, |z| and its spread, gradient "
                   "norm per block, and how far the prediction moves when the map is zeroed.")
@click.option("--run-dir", type=location.click_type(), default=None,
              help="With --health: measure this run's best.pt instead of a freshly initialised model.")
@out_option
@one_split("With --health: the split to take the batch from.", default="train_val")
@options(RuntimeConfig, "device")
def summary(profile, health, run_dir, out, split, device, **given):
    """The model's layers and parameter counts (encoder and whole model); --health for the map path's figures."""
    import torch

    from capsprep.train.config import ModelConfig
    from capsprep.train.models.registry import get_model, parameter_counts

    if run_dir is not None:
        from capsprep.train.engine.checkpoint import model_of, read
        from capsprep.train.engine.init_from import describe
        from capsprep.train.engine.run_dir import synced

        with synced(run_dir, push=False) as rd:
            ck = read(rd.local / "best.pt")  # read once: the model and what its run records
            model, cfg = model_of(ck, rd.local / "best.pt")
        model_cfg, splits = cfg.model, ck.get("splits", {})
        click.echo(describe(ck["init_from"]) if ck.get("init_from") else "initialised from nothing (its own init)")
        if ck.get("pretrain_map"):
            pm = ck["pretrain_map"]
            click.echo(f"map encoder pretrained on {splits.get('train')} (capstrain pretrain-map, epoch {ck['epoch']}: "
                       f"held-out BCE {pm['val_bce']:.4f}, {pm['val_bce_vs_pixel_mean']:.2f}x the per-pixel mean's); "
                       f"the rest at its init")
        else:
            click.echo(f"trained on {splits.get('train', cfg.train_split)}" + "".join(
                f", + {x['spec']} ({x['samples']} samples, weight {x['weight']:g})"
                for x in splits.get("also_train", ())) + f"; selected on {splits.get('val', cfg.val_split)}")
    else:
        torch.manual_seed(0)
        prof = PROFILES[profile]  # the layers fit reads of a default store: the profile's, or all of them
        model_cfg = dataclasses.replace(prof.model, layer_names=prof.layers or maplayers.DEFAULT,
                                        **values(ModelConfig, given, override=True))
        model = get_model(model_cfg)
    for name, mod in model.named_children():
        click.echo(f"{name:<14} {sum(p.numel() for p in mod.parameters()):>10,}  {mod.__class__.__name__}")
    for name, mod in (model.map_encoder() or torch.nn.Module()).named_children():
        click.echo(f"  encoder.{name:<10} {sum(p.numel() for p in mod.parameters()):>8,}")
    c = parameter_counts(model)
    click.echo(f"{model_cfg.name}: backbone {c['backbone']:,} parameters, map encoder {c['encoder']:,}; "
               f"whole model {c['total']:,}" + ("" if run_dir is not None else
                                                f" (profile {profile}, maps_of {model_cfg.maps_of})"))
    if health:
        from capsprep.train.data.stream import load_split
        from capsprep.train.engine.device import describe, resolve
        from capsprep.train.engine.health import dead_reason, format_health, health_batch, measure

        dev = resolve(device)
        click.echo(f"health measured on {describe(dev)}")
        rec = measure(model.to(dev), *(t.to(dev) for t in health_batch(load_split(out, split))))
        state = "trained (" + str(run_dir) + ")" if run_dir else f"at init (routing {model_cfg.routing})"
        click.echo(f"health {state}, {rec['batch']} samples of {split}:\n" + format_health(rec))
        reason = dead_reason(rec)
        click.echo(f"map path: DEAD: {reason}" if reason else
                   ("map path: alive" if "z_norm" in rec else "map path: none (states only)"))


@cli.command()
@out_option
@runs_dir_option
@tables_dir_option
@options(TablesConfig, "profile", "epochs", "max_train_samples", "max_val_samples", "rows", "split", "seed")
@options(RuntimeConfig, "device", "precision")
def tables(out, runs_dir, tables_dir, **given):
    """Table I and the cross-map and low-data tables: every row trained, then scored beside the baselines."""
    from capsprep.train.experiments.tables import run_tables

    cfg = TablesConfig(**values(TablesConfig, given))
    res = run_tables(out, runs_dir, tables_dir, cfg, runtime=RuntimeConfig(**values(RuntimeConfig, given)))
    for path in res["written"].values():
        click.echo(path.read_text())
    click.echo("wrote " + ", ".join(str(p) for p in res["written"].values()))


@cli.command("challenge-table")
@click.option("--dataroot", type=location.folder_type(), default=DEFAULT_DATAROOT, show_default=True,
              help="nuScenes dataroot (env CAPSPREP_DATAROOT): the devkit's metrics read its maps and annotations.")
@click.option("--version", "version", default=DEFAULT_VERSION, show_default=True,
              help="nuScenes version folder inside the dataroot (env CAPSPREP_VERSION).")
@runs_dir_option
@tables_dir_option
@one_split("The test split the rows were scored on.", required=True)
def challenge_table(dataroot: Path, version: str, runs_dir: Path, tables_dir: Path, split: str) -> None:
    """Every table row and baseline scored by the challenge's metrics -> TABLES/challenge.md / .json."""
    from capsprep.train.experiments.challenge_table import run_challenge_table

    res = run_challenge_table(dataroot, version, runs_dir, tables_dir, split)
    click.echo(res["markdown"])
    click.echo("wrote " + ", ".join(str(p) for p in res["paths"]))


def main(args: list[str] | None = None) -> None:
    """Entry point: user mistakes become one line on stderr and a non-zero exit, never a traceback."""
    run_cli(cli, "capstrain", args)
