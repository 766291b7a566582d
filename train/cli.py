"""`capstrain`: fit, eval and summary of the paper's Capsule Network on capsprep's stores."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import click

from pipeline.config import DEFAULT_OUT
from pipeline.errors import run_cli

out_option = click.option("--out", type=click.Path(path_type=Path), default=DEFAULT_OUT, show_default=True,
                          help="capsprep's processed outputs (env CAPSPREP_OUT).")
run_option = click.option("--run-dir", type=click.Path(path_type=Path), default=Path("runs/quick"),
                          show_default=True, help="Where checkpoints, metrics and results go.")


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
def cli() -> None:
    """Train and evaluate the Capsule Network of Dulian & Murray on rendered shards."""


@cli.command()
@out_option
@run_option
@click.option("--profile", type=click.Choice(["paper", "quick"]), default="quick", show_default=True,
              help="paper: Capsule_rho, 70 epochs, lr x0.1 at 5 and 20; "
                   "quick: a CPU demo (Capsule_1, 14 epochs, lr 1e-3).")
@click.option("--epochs", type=click.IntRange(min=1), default=None, help="Override the profile's epochs.")
@click.option("--batch-size", type=click.IntRange(min=1), default=None)
@click.option("--maps-of", type=click.Choice(["all", "last"]), default=None,
              help="all: Capsule-Encoder_rho (every observed step); last: Capsule-Encoder_1.")
@click.option("--routing", type=click.Choice(["inputs", "outputs"]), default=None,
              help="Normalise routing couplings over inputs (ours) or outputs (Sabour).")
@click.option("--workers", type=click.IntRange(min=0), default=0, show_default=True, help="DataLoader workers.")
@click.option("--max-train-samples", type=click.IntRange(min=1), default=None)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--resume", is_flag=True, help="Continue the run in --run-dir exactly where it stopped.")
def fit(out, run_dir, profile, epochs, batch_size, maps_of, routing, workers, max_train_samples, seed, resume):
    """Train on train, validate on train_val each epoch, keep the best checkpoint by ADE@6s."""
    from .loop import PROFILES
    from .loop import fit as run_fit

    cfg = PROFILES[profile]
    model = cfg.model
    if maps_of:
        model = dataclasses.replace(model, maps_of=maps_of)
    if routing:
        model = dataclasses.replace(model, routing=routing)
    changes = {k: v for k, v in {"epochs": epochs, "batch_size": batch_size, "max_train_samples": max_train_samples}
               .items() if v is not None}
    cfg = dataclasses.replace(cfg, model=model, workers=workers, seed=seed, **changes)
    res = run_fit(out, run_dir, cfg, resume=resume)
    click.echo(f"fit: best val ADE@6s {res['best_ade6']:.3f} m -> {run_dir}/best.pt")


@cli.command("eval")
@out_option
@run_option
@click.option("--split", type=click.Choice(["val", "train_val", "mini_val"]), default="val", show_default=True)
def eval_cmd(out, run_dir, split):
    """ADE/FDE at 1-6 s on SPLIT beside the devkit's physics baselines; results.json + plots."""
    from .report import evaluate

    res = evaluate(out, run_dir, split)
    click.echo(res["table"])
    click.echo(f"wrote {run_dir}/results.json, results.md, ade_fde.png, trajectories.png")


@cli.command()
@click.option("--maps-of", type=click.Choice(["all", "last"]), default="all", show_default=True)
def summary(maps_of):
    """The model's layers and parameter counts (encoder and whole model)."""
    from .model import CapsulePredictor, ModelConfig, parameter_counts

    model = CapsulePredictor(ModelConfig(maps_of=maps_of))
    for name, mod in model.named_children():
        click.echo(f"{name:<14} {sum(p.numel() for p in mod.parameters()):>10,}  {mod.__class__.__name__}")
    for name, mod in model.encoder.named_children():
        click.echo(f"  encoder.{name:<10} {sum(p.numel() for p in mod.parameters()):>8,}")
    c = parameter_counts(model)
    click.echo(f"encoder (backbone) {c['encoder']:,} parameters; whole model {c['total']:,}")


def main() -> None:
    """Entry point: user mistakes become one line on stderr and a non-zero exit, never a traceback."""
    run_cli(cli, "capstrain")
