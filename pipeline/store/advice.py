"""The commands that messages suggest, built from the options in force, so that advice can be pasted as printed.

A suggestion names --dataroot, --version and --out wherever they are not the defaults. They come, first to last,
from the caller (a reader knows the OUT it opened), from the command that is running (its own command line),
and from what OUT's dataset.json records, so that a message raised in a user's own Python (`StoreDataset`)
names the dataroot that OUT was made from too. Every capsprep command takes all three.
"""

from __future__ import annotations

import functools
import shlex
from pathlib import Path

WHERE = ("dataroot", "version", "out")


def _defaults() -> dict:
    from capsprep.pipeline.config import DEFAULT_DATAROOT, DEFAULT_OUT, DEFAULT_VERSION

    return {"dataroot": DEFAULT_DATAROOT, "version": DEFAULT_VERSION, "out": DEFAULT_OUT}


def _same(a, b) -> bool:
    if "://" in str(a) or "://" in str(b):
        return str(a).rstrip("/") == str(b).rstrip("/")
    return Path(a).resolve() == Path(b).resolve()


def _running() -> tuple[dict, object]:
    """(--dataroot / --version / --out given to the command that is running, its OUT given or not)."""
    import click

    ctx = click.get_current_context(silent=True)
    if ctx is None:
        return {}, None
    given = {k: ctx.params[k] for k in WHERE
             if ctx.params.get(k) is not None and ctx.get_parameter_source(k) != click.core.ParameterSource.DEFAULT}
    return given, ctx.params.get("out")


def in_force(out=None) -> dict:
    """{option: value} of the three that a suggestion must name: those in force that differ from the defaults."""
    where, running_out = _running()
    if out is not None:
        where["out"] = out
    defaults = _defaults()
    record_of = where.get("out", running_out if running_out is not None else defaults["out"])
    if not ("dataroot" in where and "version" in where):
        from capsprep.pipeline.store import dataset

        try:
            for k, v in dataset.recorded(record_of).items():
                where.setdefault(k, v)
        except Exception:  # a record that cannot be read gives no advice; the error being raised says why
            pass
    return {k: where[k] for k in WHERE if k in where and not _same(where[k], defaults[k])}


def capsprep(command: str, *, out=None, overwrite: bool = False, **options) -> str:
    """`capsprep COMMAND --option value ... [--dataroot D] [--version V] [--out O] [--overwrite]`, quoted for a
    shell. `options`: the command's own (split="val"; True for a flag; None or False to leave one out)."""
    words = ["capsprep", command]
    for name, value in [*options.items(), *in_force(out).items()]:
        flag = "--" + name.replace("_", "-")
        if value is True:
            words.append(flag)
        elif value is not None and value is not False:
            words += [flag, str(value)]
    if overwrite:
        words.append("--overwrite")
    return shlex.join(words)


def later(command: str, **options):
    """`capsprep(command, **options)` as a function of its `overwrite`, called only when a message needs it: what
    a reader is given, so that a read that succeeds looks up nothing (OUT's dataset.json may be on a bucket)."""
    return functools.partial(capsprep, command, **options)
