"""`capsprep`: the staged preprocessing pipeline. Every stage takes --dataroot, --version and --out."""

from __future__ import annotations

import functools
import time
from pathlib import Path

import click

from capsprep.pipeline import __version__
from capsprep.pipeline.config import (
    DEFAULT_DATAROOT,
    DEFAULT_OUT,
    DEFAULT_VERSION,
    EMBEDDED_DATAROOT,
    MAX_ROWS,
    MAX_SEED,
    MAX_WORKERS,
    SPLITS,
    SYNTH_MARKER,
    CropsConfig,
    InputRepresentationConfig,
    RenderConfig,
    StatesConfig,
    SynthConfig,
    TracksConfig,
)
from capsprep.pipeline.errors import CapsprepError, run_cli
from capsprep.pipeline.options import finite_float, one_split, options, values
from capsprep.pipeline.store import location


def _where_options(f, dataset_hidden: bool):
    f = click.option("--out", type=location.click_type(), default=DEFAULT_OUT, show_default=True,
                     help="Directory of processed outputs, or an object store's URL (s3://bucket/prefix; "
                          "credentials from the environment) (env CAPSPREP_OUT).")(f)
    f = click.option("--version", "version", default=DEFAULT_VERSION, show_default=True, hidden=dataset_hidden,
                     help="nuScenes version folder inside the dataroot, e.g. v1.0-trainval.")(f)
    return click.option("--dataroot", type=location.folder_type(), default=DEFAULT_DATAROOT, show_default=True,
                        hidden=dataset_hidden,
                        help="nuScenes dataroot (env CAPSPREP_DATAROOT); default: the embedded synthetic one.")(f)


def common_options(f):
    """--dataroot / --version / --out, shared by every stage so that stages chain without glue."""
    return _where_options(f, dataset_hidden=False)


def out_options(f):
    """--out for a command that reads only OUT (show, verify). --dataroot and --version are still accepted, so that
    a script may pass every command the same three, but hidden: --help lists what the command uses."""
    return _where_options(f, dataset_hidden=True)


def dataset_of_out(f):
    """--dataroot and --version, where neither the command line nor the environment gives them, from what OUT's
    dataset.json records (the first stage wrote it): a command that reads the tables again (baselines) is not told
    the dataroot twice. Given ones are checked against the record as every stage checks them."""

    @functools.wraps(f)
    def wrapper(*args, **kwargs):
        import os

        from capsprep.pipeline.store import dataset

        ctx = click.get_current_context()
        recorded = dataset.recorded(kwargs["out"])
        for name, env in (("dataroot", "CAPSPREP_DATAROOT"), ("version", "CAPSPREP_VERSION")):
            # the defaults are read from the environment at import: a set variable is a given value too
            source = ctx.get_parameter_source(name)
            given = source not in (click.core.ParameterSource.DEFAULT, None) or env in os.environ
            if recorded.get(name) and not given:
                kwargs[name] = Path(recorded[name]) if name == "dataroot" else recorded[name]
        return f(*args, **kwargs)

    return wrapper


def folder_out(f):
    """A command that measures a local folder (the plan: its free disk, its calibration's writes): --out as a
    URL is one line, before any work."""

    @functools.wraps(f)
    def wrapper(*args, **kwargs):
        if location.is_remote(kwargs.get("out")):
            raise CapsprepError(f"`capsprep {f.__name__.replace('_', '-')}` takes --out as a folder only (it measures "
                                f"local disk); every stage runs on an object store (docs/object-storage.md)")
        return f(*args, **kwargs)

    return wrapper


def locked(reads: str):
    """One run at a time per stage, split and output (`lock.py`); --out must be a folder.

    The checks that refuse a run from its arguments alone come first, because the lock writes into
    OUT and a refused run must leave OUT as it was. `reads` says what the stage reads: "tables" (the
    dataroot's version: the split, the dataroot and OUT's dataset must all match), "maps" (only the
    dataroot: the version comes from the tracks, as the stage itself checks), or "out" (only OUT)."""

    def wrap(f):
        @functools.wraps(f)
        def wrapper(*args, **kwargs):
            from capsprep.pipeline.devkit.door import check_dataroot
            from capsprep.pipeline.splits import check_split
            from capsprep.pipeline.store import dataset
            from capsprep.pipeline.store.lock import output_lock

            out = kwargs["out"]
            if location.is_remote(out):
                location.check_reachable(out)
            elif Path(out).exists() and not Path(out).is_dir():
                raise CapsprepError(f"--out {out} is a file, not a folder")
            if reads == "tables":
                check_split(kwargs["version"], kwargs["split"])
                check_dataroot(kwargs["dataroot"], kwargs["version"])
                dataset.check(out, kwargs["dataroot"], kwargs["version"])
            elif reads == "maps":
                dataset.check(out, kwargs["dataroot"], None)
            if location.is_remote(out):  # no flock there: a store's commit refuses a second writer instead
                return f(*args, **kwargs)
            with output_lock(out, f"{f.__name__}-{kwargs.get('split', 'all')}"):
                return f(*args, **kwargs)

        return wrapper

    return wrap


split_option = one_split("Prediction-challenge split.", required=True)


def many_splits(help: str):
    """--split of a command that takes several (repeatable)."""
    return click.option("--split", "split_names", type=click.Choice(SPLITS), multiple=True, help=help)


def workers_option(default: int, help: str):
    return click.option("--workers", type=click.IntRange(min=1, max=MAX_WORKERS), default=default, show_default=True,
                        help=help)


def runner_options(f):
    """--workers / --scheduler / --scheduler-timeout of the stages that write shards (render, input-representation)."""
    from capsprep.pipeline.store.cluster import TIMEOUT_S

    f = click.option("--scheduler-timeout", type=finite_float(min=0, min_open=True, max=3600), default=TIMEOUT_S,
                     show_default=True, metavar="SECONDS",
                     help="How long to wait for the --scheduler to answer before giving up.")(f)
    f = click.option("--scheduler", default=None, metavar="ADDRESS|local:N",
                     help="Run the shard tasks on a Dask cluster: a scheduler's address (tcp://host:8786; the "
                          "workers must see OUT at the same path, or OUT is a bucket) or local:N for a "
                          "LocalCluster of N workers here.")(f)
    return workers_option(1, "Worker processes; each writes whole shards (never more than there are shards).")(f)


def one_runner(workers: int, scheduler: str | None) -> None:
    if scheduler is not None and workers != 1:
        raise click.UsageError("--workers forks local processes, --scheduler uses a Dask cluster's: pass one")


class PipelineOrder(click.Group):
    """`--help` lists the commands in the order they are defined here, which is the pipeline's, and an alias
    (a command added under a second name) once, under its own name."""

    def list_commands(self, ctx) -> list[str]:
        seen, names = set(), []
        for name, cmd in self.commands.items():
            if id(cmd) not in seen and cmd.name == name:
                seen.add(id(cmd))
                names.append(name)
        return names


@click.group(cls=PipelineOrder, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, "-V", "--version", "--version-info", prog_name="capsprep")
def cli() -> None:
    """Preprocess nuScenes for map-aware motion prediction (Dulian & Murray, Capsule Networks).

    Stages, in order: synth (only for the embedded dataset) -> tracks -> states -> render -> baselines;
    input-representation and trajectory-sets feed Table II's MTP and CoverNet.
    """


@cli.command()
@click.argument("out", type=location.folder_type(), default=EMBEDDED_DATAROOT)
@click.option("--seed", type=click.IntRange(min=0, max=MAX_SEED), default=SynthConfig.seed, show_default=True)
@click.option("--scenes", type=click.IntRange(min=3, max=SynthConfig.FULL_SCENES), default=None,
              help=f"Number of 20 s scenes (>= 3 so that every split gets one)  [default: {SynthConfig.scenes}; "
                   f"{SynthConfig.FULL_SCENES} with --full]")
@click.option("--city", is_flag=True, help="Make boston-seaport a city-sized grid (thousands of lanes).")
@click.option("--full", is_flag=True, help="v1.0-trainval's size: all four maps city-sized (40-85 MB each) and driven "
                                           "on in its shares, and all 850 trainval scenes (nuScenes' 500 train / 200 "
                                           "train_val / 150 val) unless --scenes says fewer.")
@click.option("--mini", is_flag=True, help="Write v1.0-mini as nuScenes ships it: the 10 mini scenes, whose "
                                           "prediction split has only mini_train and mini_val (ignores --scenes).")
@click.option("--junctions/--no-junctions", default=SynthConfig.junctions, show_default=True,
              help="[ours] Centre every scene on a junction, whose cars turn at 60 % of junctions (37 % without): "
                   "futures that turn as often as real traffic's.")
@click.option("--overwrite", is_flag=True, help="Replace an embedded dataroot that synth wrote before (never another "
                                                "folder: OUT must be empty, missing or hold SYNTH.json).")
def synth(out: Path, seed: int, scenes: int | None, city: bool, full: bool, mini: bool, junctions: bool,
          overwrite: bool) -> None:
    """Write the embedded nuScenes-format dataroot to OUT (tables, map expansion, prediction split)."""
    from capsprep.pipeline.progress import bar as progress_bar
    from capsprep.pipeline.store.atomic import atomic_dir
    from capsprep.pipeline.synth import write_dataroot

    _check_synth_target(out, overwrite)
    if full and mini:
        raise CapsprepError("--full and --mini: choose one (the full trainval, or the mini download)")
    scenes = 10 if mini else scenes or (SynthConfig.FULL_SCENES if full else SynthConfig.scenes)
    cfg = SynthConfig(seed=seed, scenes=scenes, city=city or full, four_cities=full, mini=mini, junctions=junctions)
    t0 = time.perf_counter()
    with progress_bar(cfg.scenes, "synth scenes", "scene") as bar, \
            atomic_dir(out, overwrite=True) as tmp:
        summary = write_dataroot(tmp, cfg, progress=bar.update)
    dt = time.perf_counter() - t0
    click.echo(f"wrote {out} ({summary['version']}): {summary['scenes']} scenes, {summary['instances']} instances, "
               f"{summary['annotations']} annotations in {dt:.1f} s")
    for split in (s for s in SPLITS if s in summary["scenes_per_split"]):
        click.echo(f"  {split:<10} {summary['scenes_per_split'].get(split, 0):>4} scenes "
                   f"{summary['entries_per_split'].get(split, 0):>6} challenge entries")
    click.echo("  lanes (graph): " + ", ".join(f"{k} {v}" for k, v in summary["lanes"].items()))


def _check_synth_target(out: Path, overwrite: bool) -> None:
    """synth replaces only what it wrote: an empty or missing folder, or (with --overwrite) an embedded dataroot.
    Anything else may be a user's own nuScenes, and is refused before anything is written."""
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise CapsprepError(f"{out} is not a folder: synth writes a dataroot folder")
    if not out.exists() or not any(out.iterdir()):
        return
    if not (out / SYNTH_MARKER).is_file():
        raise CapsprepError(f"{out} is not empty and is no embedded dataroot (no {SYNTH_MARKER}): synth never "
                            f"replaces a folder it did not write; choose an empty or new folder")
    if not overwrite:
        raise CapsprepError(f"{out} already holds an embedded dataroot; pass --overwrite to replace it")


@cli.command("splits")
@click.option("--version", "version", default=DEFAULT_VERSION, show_default=True)
@click.option("--role", type=click.Choice(["own", "train", "val", "test"]), default="own", show_default=True,
              help="own: the splits `make preprocess` processes; train / val / test: the one that plays that role.")
def splits_cmd(version: str, role: str) -> None:
    """Print the prediction-challenge splits of a nuScenes version (e.g. for the Makefile)."""
    from capsprep.pipeline.splits import splits_of

    vs = splits_of(version)
    click.echo(" ".join(vs.own) if role == "own" else getattr(vs, role))


@cli.command()
@common_options
@many_splits("A split to plan (repeatable; default: the ones make preprocess processes).")
@workers_option(1, "Render workers, as the run will use them: render's default, 1 (capsprep preprocess: 2).")
@click.option("--json", "as_json", is_flag=True, help="One object per split and stage: split, stage, entries, "
                                                      "disk_bytes, peak_rss_bytes, seconds, done.")
@click.option("--require-disk", is_flag=True, help="Exit non-zero when the disk free at OUT is below the plan's need.")
@folder_out
def plan(dataroot: Path, version: str, out: Path, split_names: tuple[str, ...], workers: int, as_json: bool,
         require_disk: bool) -> None:
    """What each stage of make preprocess will cost here (entries, disk, peak memory, time), measured on a
    sample before anything is built."""
    from capsprep.pipeline.splits import splits_of
    from capsprep.pipeline.tools import plan as planner

    names = list(split_names) or list(splits_of(version).own)
    result = planner.plan(dataroot, version, out, names, workers, RenderConfig().shard_samples)
    free, need = planner.free_bytes(out), sum(c.disk_bytes for c in result["costs"])
    click.echo(planner.to_json(result["costs"]) if as_json else planner.format_plan(result, free, out))
    problem = planner.disk_problem(need, free, out)
    if require_disk and problem:
        raise CapsprepError(problem)


def _print_stage(name: str, summary: dict) -> None:
    if summary["written"] is None:
        click.echo(f"{name} {summary['split']}: up to date ({summary['path']}); --overwrite to redo")
        return
    skipped = {k: v for k, v in summary.get("skipped", {}).items() if v}
    skip_txt = ", ".join(f"{k} {v}" for k, v in skipped.items()) or "none"
    click.echo(f"{name} {summary['split']}: {summary['written']} entries written, skipped: {skip_txt}, "
               f"{summary['elapsed']:.2f} s -> {summary['path']}")


@cli.command()
@common_options
@split_option
@options(TracksConfig, "history_s", "future_s")
@click.option("--overwrite", is_flag=True, help="Recompute even when the output is up to date.")
@locked(reads="tables")
def tracks(dataroot: Path, version: str, out: Path, split: str, overwrite: bool, **given) -> None:
    """Stage 1: past/future windows of every challenge entry -> OUT/tracks/SPLIT.parquet."""
    from capsprep.pipeline.stages.tracks import run_tracks

    cfg = TracksConfig(**values(TracksConfig, given))
    _print_stage("tracks", run_tracks(dataroot, version, out, split, cfg, overwrite))


@cli.command()
@common_options
@split_option
@click.option("--stats-split", type=click.Choice(SPLITS), default=None,
              help="Split whose states give the standardisation mean/std (default: the version's training "
                   "split: train for trainval, mini_train for mini). Needs that split's tracks.")
@click.option("--overwrite", is_flag=True, help="Recompute even when the output is up to date.")
@locked(reads="out")
def states(dataroot: Path, version: str, out: Path, split: str, stats_split: str | None, overwrite: bool) -> None:
    """Stage 2: state rows [v_x, v_y, a_x, a_y, yaw] and targets -> OUT/states/SPLIT.parquet.

    The rows are stored raw; one named split's statistics (states/stats-<split>.json, also in the render store's
    attrs) are what the trainer's loader standardises every split with.
    """
    from capsprep.pipeline.stages.states import run_states

    res = run_states(out, split, overwrite=overwrite, stats_split=stats_split)
    _print_stage("states", res)
    click.echo(f"  raw values stored; the loader standardises them with the statistics of {res['stats_split']} "
               f"({out}/states/stats-{res['stats_split']}.json)")
    if res["unscaled"]:
        click.echo(f"  {', '.join(res['unscaled'])}: no spread on {res['stats_split']} (std below "
                   f"{StatesConfig().std_floor:g}): left unscaled (divided by 1)")


@cli.command()
@common_options
@split_option
@runner_options
@options(RenderConfig, "shard_samples", "rotate_to_heading", "extent_m", "px_per_m", "map_source", "layers",
         "line_width_m")
@click.option("--overwrite", is_flag=True, help="Replace a store made with another config or schema.")
@locked(reads="maps")
def render(dataroot: Path, version: str, out: Path, split: str, workers: int, scheduler: str | None,
           scheduler_timeout: float, overwrite: bool, **given) -> None:
    """Stage 3: 64x64 semantic layers -> OUT/render/SPLIT.zarr + SPLIT.index.parquet."""
    from capsprep.pipeline.stages.render import run_render

    one_runner(workers, scheduler)
    try:
        cfg = RenderConfig(**values(RenderConfig, given))
    except ValueError as e:
        raise CapsprepError(str(e)) from None
    res = run_render(dataroot, out, split, cfg, workers=workers, overwrite=overwrite, scheduler=scheduler,
                     scheduler_timeout_s=scheduler_timeout)
    if res["written"] is None:
        click.echo(f"render {split}: up to date ({res['path']}); --overwrite to redo")
        return
    flagged = ", ".join(f"{k} {v}" for k, v in res["flagged"].items() if v) or "none"
    click.echo(f"render {split}: {res['samples']} samples ({res['written']} rendered now), flagged: {flagged}, "
               f"{res['bytes'] / 1e6:.1f} MB ({res['bytes'] / res['samples'] / 1e3:.1f} kB/sample), "
               f"{res['elapsed']:.1f} s -> {res['path']}")
    for name, layers in res["dropped"].items():
        click.echo(f"  map {name}: invalid polygons left out (not drawn): " + ", ".join(
            f"{layer} {n} ({area:,.0f} m2)" for layer, (n, area) in layers.items()))


@cli.command()
@common_options
@many_splits("A split to process (repeatable; default: every split of the version).")
@workers_option(2, "Render's worker processes (and the plan's).")
@options(TracksConfig, "history_s", "future_s")
@options(RenderConfig, "shard_samples", "rotate_to_heading", "extent_m", "px_per_m", "map_source", "layers",
         "line_width_m")
@click.option("--plan/--no-plan", "with_plan", default=True, show_default=True,
              help="Measure the run's cost first and refuse to start when OUT's disk cannot hold it.")
@click.option("--overwrite", is_flag=True, help="Recompute every stage even when its output is up to date.")
@click.pass_context
def preprocess(ctx, dataroot: Path, version: str, out: Path, split_names: tuple[str, ...], workers: int,
               with_plan: bool, overwrite: bool, **given) -> None:
    """The whole pipeline: the plan, then tracks, states and render of every split (what `make preprocess` runs).

    Each stage runs as its own command would, with these options; a stage already up to date is skipped, so a
    rerun after a failure resumes where it stopped. The version's training split's tracks are made too when it
    is not among the splits: its statistics standardise every split's states."""
    from capsprep.pipeline.splits import check_split, splits_of

    names = list(dict.fromkeys(split_names)) or list(splits_of(version).own)
    for name in names:
        check_split(version, name)
    tracks_given = {k: given[k] for k in ("history_s", "future_s")}
    render_given = {k: v for k, v in given.items() if k not in tracks_given}
    try:  # a config the stages would refuse is refused here, before any work
        TracksConfig(**values(TracksConfig, tracks_given))
        RenderConfig(**values(RenderConfig, render_given))
    except ValueError as e:
        raise CapsprepError(str(e)) from None
    t0 = time.perf_counter()
    common = {"dataroot": dataroot, "version": version, "out": out}
    if with_plan and location.is_remote(out):
        click.echo(f"plan: skipped ({out} is an object store: the plan measures a folder)")
    elif with_plan:
        ctx.invoke(plan, **common, split_names=tuple(names), workers=workers, as_json=False, require_disk=True)
    stats = splits_of(version).train  # every split's states are standardised with its statistics: its tracks too
    given_here = {k for k in given if ctx.get_parameter_source(k) == click.core.ParameterSource.COMMANDLINE}
    for name in names + ([stats] if stats not in names else []):
        _stage_process(tracks, **common, split=name, overwrite=overwrite,
                       **{k: v for k, v in tracks_given.items() if k in given_here})
    for name in names:
        _stage_process(states, **common, split=name, overwrite=overwrite)
    for name in names:
        _stage_process(render, **common, split=name, workers=workers, overwrite=overwrite,
                       **{k: v for k, v in render_given.items() if k in given_here})
    click.echo(f"preprocess: {len(names)} splits ({', '.join(names)}), tracks, states and render, "
               f"{time.perf_counter() - t0:.1f} s -> {out}")


def _stage_process(command: click.Command, **values) -> None:
    """`command` with these values in a process of its own, as `capsprep COMMAND ...` on the command line: each
    stage's memory is its own (render's forked workers never inherit the devkit's tables that tracks loaded),
    and its one-line error is its own. A stage that fails stops the pipeline with its exit status."""
    import subprocess
    import sys

    args = [command.name]
    for p in command.params:
        if p.name not in values or values[p.name] is None:
            continue
        v = values[p.name]
        if getattr(p, "is_flag", False):
            args += [p.opts[0]] if v else []
        else:
            args += [p.opts[0], ",".join(map(str, v)) if isinstance(v, tuple) else repr(v) if isinstance(v, float)
                     else str(v)]
    def stream(f):  # the caller's own streams, live; captured and passed on where they are not files (tests)
        try:
            f.fileno()
            return None
        except (AttributeError, OSError, ValueError):
            return subprocess.PIPE

    proc = subprocess.run([sys.executable, "-c", "from capsprep.pipeline.cli import main; main()", *args],
                          stdout=stream(sys.stdout), stderr=stream(sys.stderr), text=True)
    for text, f in ((proc.stdout, sys.stdout), (proc.stderr, sys.stderr)):
        if text:
            f.write(text)
    if proc.returncode != 0:
        raise SystemExit(proc.returncode)  # the stage said why, in its one line


@cli.command()
@common_options
@options(CropsConfig, "crops", "maps", "seed", "jitter_m", "yaw_jitter_deg")
@options(RenderConfig, "extent_m", "px_per_m", "layers", "line_width_m")
@click.option("--overwrite", is_flag=True, help="Replace a crops store made with other maps or configs.")
@locked(reads="maps")
def crops(dataroot: Path, version: str, out: Path, overwrite: bool, **given) -> None:
    """Map crops with no trajectory -> OUT/crops/map_crops.zarr, to pretrain the map encoder on
    (`capstrain pretrain-map`). Use the render options of the stores the encoder will then read."""
    from capsprep.pipeline.stages.map_crops import run_crops

    try:
        cfg, rcfg = CropsConfig(**values(CropsConfig, given)), RenderConfig(**values(RenderConfig, given))
    except ValueError as e:
        raise CapsprepError(str(e)) from None
    res = run_crops(dataroot, out, cfg, rcfg, overwrite=overwrite)
    if res["written"] is None:
        click.echo(f"crops: up to date ({res['path']}); --overwrite to redo")
        return
    per = ", ".join(f"{k} {v}" for k, v in res["per_map"].items())
    off = sum(res["left_out"].values())
    click.echo(f"crops: {res['written']} crops ({per}), {len(res['layers'])} layers, {res['bytes'] / 1e6:.1f} MB"
               f"{f', {off} lane poses off the maps left out' if off else ''}, {res['elapsed']:.1f} s -> {res['path']}")


@cli.command("input-representation")
@common_options
@split_option
@options(InputRepresentationConfig, "resolution", "shard_samples")
@runner_options
@click.option("--overwrite", is_flag=True, help="Replace a store made with another config or render.")
@locked(reads="tables")
def input_representation(dataroot: Path, version: str, out: Path, split: str, workers: int, scheduler: str | None,
                         scheduler_timeout: float, overwrite: bool, **given) -> None:
    """The devkit's input representation for MTP / CoverNet -> OUT/raster/SPLIT.zarr (render's rows)."""
    from capsprep.pipeline.stages.input_representation import run_input_representation

    one_runner(workers, scheduler)
    cfg = InputRepresentationConfig(**values(InputRepresentationConfig, given))
    resolution = cfg.resolution
    res = run_input_representation(dataroot, version, out, split, cfg, workers=workers, overwrite=overwrite,
                                   scheduler=scheduler, scheduler_timeout_s=scheduler_timeout)
    if res["written"] is None:
        click.echo(f"input-representation {split}: up to date ({res['path']}); --overwrite to redo")
        return
    h, w = res["size"]
    click.echo(f"input-representation {split}: {res['samples']} samples ({res['written']} drawn now), {h}x{w} px at "
               f"{resolution} m/px, {res['bytes'] / 1e6:.1f} MB, {res['elapsed']:.1f} s "
               f"({res['written'] / res['elapsed']:.1f} samples/s) -> {res['path']}")


# Its name before the devkit's image was called the input representation ("raster" is our rasteriser):
# scripts that call it keep working.
cli.add_command(input_representation, "raster")


@cli.command("trajectory-sets")
@common_options
@one_split("Split whose (unflagged) futures the sets cover.", default="train")
@click.option("--epsilon", "epsilons", type=finite_float(min=0, min_open=True, max=1000), multiple=True,
              help="Coverage radius in m (repeatable; default 8, 4 and 2, the CoverNet paper's).")
@click.option("--overwrite", is_flag=True, help="Rebuild even when a set is up to date.")
@locked(reads="out")
def trajectory_sets(dataroot: Path, version: str, out: Path, split: str, epsilons: tuple, overwrite: bool) -> None:
    """CoverNet's fixed trajectory sets by greedy set cover -> OUT/trajectory_sets/epsilon_E.pkl."""
    from capsprep.pipeline.stages.trajectory_sets import EPSILONS, build_sets

    for rec in build_sets(out, epsilons or EPSILONS, split, overwrite, progress=False):
        state = "built" if rec["written"] else "up to date"
        click.echo(f"trajectory set epsilon {rec['epsilon']:g} m: {rec['size']} trajectories cover the "
                   f"{rec['futures']} futures of {split} ({state}) -> {rec['path']}")


@cli.command()
@common_options
@split_option
@click.option("--overwrite", is_flag=True, help="Recompute even when the predictions are up to date.")
@dataset_of_out
@locked(reads="tables")
def baselines(dataroot: Path, version: str, out: Path, split: str, overwrite: bool) -> None:
    """The devkit's ConstantVelocityHeading and PhysicsOracle on every rendered sample -> OUT/baselines/."""
    from capsprep.pipeline.stages.baselines import run_baselines

    res = run_baselines(dataroot, version, out, split, overwrite)
    if res["written"] is None:
        click.echo(f"baselines {split}: up to date ({res['path']})")
    else:
        click.echo(f"baselines {split}: {res['written']} samples, {res['elapsed']:.1f} s -> {res['path']}")


@cli.command()
@out_options
@split_option
@click.option("--index", "row", type=click.IntRange(min=0, max=MAX_ROWS), default=None,
              help="Row of the sample in the store.")
@click.option("--token", default=None, help="Entry '<instance>_<sample>' (or a sample token).")
@click.option("--png", type=location.folder_type(), default=None, help="Output PNG (default OUT/show/...).")
def show(dataroot: Path, version: str, out: Path, split: str, row: int | None, token: str | None,
         png: Path | None) -> None:
    """Picture of one sample: its layers x T steps, with past and future path over the last chunk."""
    from capsprep.pipeline.tools.show import show_sample

    path = show_sample(out, split, row=row, token=token, png=png)
    click.echo(f"wrote {path}")


@cli.command()
@out_options
@split_option
def verify(dataroot: Path, version: str, out: Path, split: str) -> None:
    """Check a split's outputs end to end: every shard decodes, checksums hold, the index matches the store."""
    from capsprep.pipeline.tools.verify import verify as run_verify

    summary, problems = run_verify(out, split)
    click.echo(f"verify {split} ({out}):")
    for line in summary:
        click.echo(f"  ok  {line}")
    for line in problems:
        click.echo(f"  BAD {line}")
    if problems:
        raise CapsprepError(f"{len(problems)} problem(s) in the outputs of {split}; first: {problems[0]}")
    click.echo(f"verify {split}: all outputs are intact")


@cli.command()
@common_options
@click.option("--submission", type=location.folder_type(), required=True,
              help="JSON list of serialised devkit Predictions (`capstrain predict` writes them).")
@split_option
def metrics(dataroot: Path, version: str, out: Path, submission: Path, split: str) -> None:
    """The prediction challenge's metrics (devkit compute_metrics, predict_2020_icra.json).

    Writes SUBMISSION_metrics.json beside the submission."""
    from capsprep.pipeline.devkit.challenge import metrics_table, run_metrics

    res = run_metrics(dataroot, version, submission, split)
    click.echo(f"metrics {split}: {res['n']} of {res['entries']} challenge entries predicted "
               f"(maps and drivable-area masks {res['setup_s']:.1f} s, scoring {res['score_s']:.1f} s)")
    for name, value in metrics_table(res["results"]):
        click.echo(f"  {name:<14} {value:8.4f}")
    click.echo(f"wrote {res['path']}")


@cli.command("challenge-table", hidden=True, context_settings={"ignore_unknown_options": True},
             add_help_option=False)
@click.argument("args", nargs=-1, type=click.UNPROCESSED)
def challenge_table(args) -> None:
    """Moved to the trainer, which writes the rows it scores."""
    command = " ".join(("capstrain", "challenge-table", *args))
    raise CapsprepError(f"the challenge table moved to the trainer: run `{command}`")


def main(args: list[str] | None = None) -> None:
    """Entry point: user mistakes become one line on stderr and a non-zero exit, never a traceback."""
    run_cli(cli, "capsprep", args)
