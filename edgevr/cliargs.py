"""Command-line flags from a config dataclass, and the dataclass back from the parsed flags.

A config dataclass describes its own flags. Each field becomes `--field-name` (underscores to dashes) with the
field's type (int, float, str, or one of them `| None`), its default, and what `arg(...)` puts in its metadata
(help, choices, a parsing `type` for anything else, required, cli=False to keep it off the command line):

    @dataclass
    class BenchConfig:
        model: str = field(default="small-qwen2.5-vl", metadata=arg("a preset or a checkpoint directory"))
        image_size: tuple[int, int] = field(default=(640, 360), metadata=arg("WxH", type=size_type))
        dtype: str = field(default="fp32", metadata=arg(choices=DTYPES))
        reps: int = 5

    add_fields(parser, BenchConfig)        # --model, --image-size, --dtype, --reps
    cfg = from_args(BenchConfig, args)     # BenchConfig(model=args.model, ...)

A bool field is a switch: `--name` when its default is False, `--no-name` when it is True. With sparse=True
every flag defaults to None, so from_args(cls, args, base) layers the flags that were given over `base` (for
example a JSON file read with read_config) over the field defaults; `edgevr train --config` works that way.

Also here, for every command: add_model_args (the model / reasoner / loop-layout flags of run, eval and
ablate, from the ModelArgs fields; a config that inherits ModelArgs gets them as fields too) and parse_size /
size_type (WIDTHxHEIGHT). This module imports nothing from edgevr but errors and constants.
"""

from __future__ import annotations

import argparse
import json
import types
import typing
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path

from edgevr.constants import ABLATIONS, DEFAULT_MODEL, DTYPES, ORDERS, TORCH_QUANTS
from edgevr.errors import EdgevrError


def arg(help: str | None = None, *, choices=None, type=None, required: bool = False, cli: bool = True) -> dict:
    """Field metadata for add_fields: `field(default=..., metadata=arg("what it is", choices=...))`."""
    return {"cli": dict(help=help, choices=choices, type=type, required=required, cli=cli)}


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _value_type(hint):
    """int for `int`, `int | None` or `Optional[int]`; the hint itself otherwise."""
    inner = [a for a in typing.get_args(hint) if a is not type(None)]
    if typing.get_origin(hint) in (typing.Union, types.UnionType) and len(inner) == 1:
        return inner[0]
    return hint


def _default(f):
    if f.default is not MISSING:
        return f.default
    if f.default_factory is not MISSING:
        return f.default_factory()
    return None


def add_fields(p: argparse.ArgumentParser, cls, *, only=None, exclude=(), sparse: bool = False) -> None:
    """One flag per field of the dataclass `cls` (in field order); `only` / `exclude` pick fields by name."""
    hints = typing.get_type_hints(cls)
    for f in fields(cls):
        meta = f.metadata.get("cli", {})
        if not meta.get("cli", True) or f.name in exclude or (only is not None and f.name not in only):
            continue
        default, kind, help = _default(f), meta.get("type") or _value_type(hints[f.name]), meta.get("help")
        if sparse and kind is not bool and "default" not in (help or ""):
            help = f"{help} (default: {default})" if help else f"default: {default}"
        if kind is bool:
            on = not default
            name = flag(f.name) if on else "--no-" + f.name.replace("_", "-")
            if sparse:
                p.add_argument(name, dest=f.name, action="store_const", const=on, default=None, help=help)
            else:
                p.add_argument(name, dest=f.name, action="store_true" if on else "store_false", help=help)
            continue
        if kind not in (int, float, str) and meta.get("type") is None:
            raise TypeError(f"{cls.__name__}.{f.name}: give arg(type=...) to parse a {hints[f.name]} flag")
        extra = {k: meta[k] for k in ("choices",) if meta.get(k) is not None}
        if meta.get("required"):
            extra["required"] = True
        else:
            extra["default"] = None if sparse else default
        p.add_argument(flag(f.name), dest=f.name, type=None if kind is str else kind, help=help, **extra)


def from_args(cls, args: argparse.Namespace, base: dict | None = None, **override):
    """cls(...) from the field defaults, then `base`, then every flag in `args` that is not None, then override."""
    names = {f.name for f in fields(cls)}
    values = {k: v for k, v in (base or {}).items() if k in names}
    values.update({k: v for k, v in vars(args).items() if k in names and v is not None})
    values.update(override)
    return cls(**values)


def read_config(path: str | None, *classes) -> dict:
    """A JSON object of fields of `classes` ({} without a path); keys starting with "_" are comments."""
    if not path:
        return {}
    try:
        raw = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise EdgevrError(f"--config {path}: {e}") from None
    if not isinstance(raw, dict):
        raise EdgevrError(f"--config {path}: expected a JSON object")
    raw = {k: v for k, v in raw.items() if not k.startswith("_")}
    unknown = set(raw) - {f.name for cls in classes for f in fields(cls)}
    if unknown:
        raise EdgevrError(f"--config {path}: unknown keys {', '.join(sorted(unknown))}")
    return raw


def parse_size(text) -> tuple[int, int]:
    """'640x360' -> (640, 360)."""
    try:
        w, h = str(text).lower().split("x")
        return int(w), int(h)
    except ValueError:
        raise EdgevrError(f"expected WIDTHxHEIGHT, got {text!r}") from None


def size_type(text: str) -> tuple[int, int]:
    """parse_size as an argparse `type` (a bad value is argparse's usage error)."""
    try:
        return parse_size(text)
    except EdgevrError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


@dataclass(kw_only=True)
class ModelArgs:
    """The model and the loop's layout. Keyword-only, so a config inheriting it keeps its own positional fields."""

    model: str = field(default=DEFAULT_MODEL, metadata=arg("a preset name or a local checkpoint directory"))
    reasoner: str = field(default="auto", metadata=arg(
        "a trained reasoner directory, random:SEED (seeded, non-zero hint), init, none, or auto (a shipped model's "
        "trained reasoner, random:0 for a random preset; a checkpoint needs an explicit choice)"))
    order: str = field(default="image_first", metadata=arg(choices=ORDERS))
    ablation: str | None = field(default=None, metadata=arg(choices=ABLATIONS))
    dtype: str = field(default="fp32", metadata=arg(choices=DTYPES))
    quant: str = field(default="none", metadata=arg(
        "bitsandbytes weights for the torch backend", choices=TORCH_QUANTS))
    seed: int = field(default=0, metadata=arg("weight seed of a preset"))


def add_model_args(p: argparse.ArgumentParser, only=None) -> None:
    add_fields(p, ModelArgs, only=only)
