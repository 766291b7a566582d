"""Command-line options derived from the config dataclasses: each option's default, type, range, choices and
help are its field's (the help and any range in the field's metadata, `doc(...)`), written once, there.

    @options(RenderConfig, "extent_m", "px_per_m")               # --extent-m, --px-per-m, the config's defaults
    @options(TrainConfig, "epochs", "lr", override=True)         # default None: "keep the profile's"
    def cmd(**given): cfg = dataclasses.replace(base, **values(TrainConfig, given, override=True))

A field's option is `--field-name` unless its metadata names it (`flag="--rotate"`). bool fields are flags
(`--x/--no-x` for an override); tuple[int, ...] fields take "1,2,3"; tuple[str, ...] fields "a,b,c".
"""

from __future__ import annotations

import dataclasses
import math
import typing

import click


def doc(help: str, flag: str | None = None, choices: tuple | None = None, **click_type) -> dict:
    """A field's metadata: its option's help, its flag (default --field-name), its choices, and a numeric
    range for click (min=, max=, min_open=, max_open=)."""
    return {"help": help, "flag": flag, "choices": choices, "range": click_type}


def _field(cls, name: str) -> dataclasses.Field:
    try:
        return next(f for f in dataclasses.fields(cls) if f.name == name)
    except StopIteration:
        raise AssertionError(f"{cls.__name__} has no field {name!r}") from None


def _default(f: dataclasses.Field):
    return f.default_factory() if f.default is dataclasses.MISSING else f.default


class _Tuple(click.ParamType):
    """'a,b,c' -> a tuple of the element type."""

    def __init__(self, element: type):
        self.element, self.name = element, f"{element.__name__},..."

    def convert(self, value, param, ctx):
        if isinstance(value, tuple):
            return value
        try:
            return tuple(self.element(x.strip()) for x in str(value).split(",") if x.strip())
        except ValueError:
            self.fail(f"expected comma-separated {self.element.__name__}s, got {value!r}", param, ctx)


class FiniteFloat(click.FloatRange):
    """A float option that is a finite number within its range: click's FloatRange lets NaN through every bound
    (no comparison with NaN is true) and ±inf through an open side. Every float option is one of these."""

    name = "finite float"

    def convert(self, value, param, ctx):
        number = super().convert(value, param, ctx)
        if not math.isfinite(number):
            self.fail(f"{value!r} is not a finite number", param, ctx)
        return number


def finite_float(**bounds) -> FiniteFloat:
    """The click type of a float option: finite, within `bounds` (min=, max=, min_open=, max_open=)."""
    return FiniteFloat(**bounds)


def _click_type(hint, meta: dict):
    if meta.get("choices"):
        return click.Choice(list(meta["choices"]))
    base = typing.get_args(hint)[0] if type(None) in typing.get_args(hint) else hint  # int | None -> int
    if typing.get_origin(base) is tuple:
        return _Tuple(typing.get_args(base)[0])
    rng = meta.get("range") or {}
    if base is int:
        return click.IntRange(**rng) if rng else int
    if base is float:
        return finite_float(**rng)
    return str


def option(cls, name: str, override: bool = False):
    """The click option of one field of `cls`; with `override` its default is None ("keep the base config's")."""
    f = _field(cls, name)
    meta, hint = dict(f.metadata), typing.get_type_hints(cls)[name]
    flag = meta.get("flag") or "--" + name.replace("_", "-")
    help_text = meta.get("help", "")
    default = None if override else _default(f)
    if hint is bool:
        decl = f"{flag}/--no-{flag[2:]}" if override else flag
        return click.option(decl, name, default=default, help=help_text, is_flag=not override or None)
    show = not override and default not in (None, "", ())
    shown = ",".join(map(str, default)) if isinstance(default, tuple) else default
    return click.option(flag, name, type=_click_type(hint, meta), default=shown if not override else None,
                        show_default=show, help=help_text)


def options(cls, *names: str, override: bool = False):
    """A decorator adding the options of these fields, in this order (as --help lists them)."""
    def wrap(fn):
        for name in reversed(names):
            fn = option(cls, name, override)(fn)
        return fn
    return wrap


def values(cls, given: dict, override: bool = False) -> dict:
    """The fields of `cls` among a command's arguments (with `override`, only those given on the line)."""
    names = {f.name for f in dataclasses.fields(cls)}
    return {k: v for k, v in given.items() if k in names and not (override and v is None)}



def one_split(help: str, required: bool = False, default: str | None = None, choices=None):
    """`--split` that takes one split. Click keeps the last of a repeated option silently (`--split train
    --split val` ran val alone); this option is given once, or refused in one line that says what runs several.
    The same for every command that takes one split."""
    from capsprep.pipeline.splits import ALL_SPLITS

    def once(ctx, param, value: tuple):
        if len(value) > 1:
            raise click.BadParameter(f"given {len(value)} times ({', '.join(value)}): this command takes one "
                                     f"split; `capsprep preprocess` takes several (--split A --split B)", ctx, param)
        return value[0] if value else default

    return click.option("--split", type=click.Choice(choices or ALL_SPLITS), multiple=True, required=required,
                        callback=once, help=help + (f"  [default: {default}]" if default else ""))
