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

Numbers are range-checked: `arg(range=(lo, hi))` (or one of the Range constants below as `type`) is checked
when the flag is parsed and again by from_args (so values from a --config file are checked too); every float
field must be finite. Hand-built parsers use the same Range constants as `type` (POSITIVE_INT, UNIT, SEED ...)
and out_dir / out_file for output paths, checked before any work starts. Parser turns every usage error into
one EdgevrError line (edgevr.cli uses it for every sub-command).

Also here, for every command: add_model_args (the model / reasoner / loop-layout flags of run, eval and
ablate, from the ModelArgs fields; a config that inherits ModelArgs gets them as fields too) and parse_size /
size_type (WIDTHxHEIGHT). This module imports nothing from edgevr but errors and constants.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import types
import typing
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path

from edgevr.constants import ABLATIONS, DECODES, DEFAULT_MODEL, DTYPES, ORDERS, PASS2_LAYOUTS, TORCH_QUANTS
from edgevr.errors import EdgevrError


class Parser(argparse.ArgumentParser):
    """argparse whose usage errors (a bad or missing flag) are one EdgevrError line instead of usage + exit."""

    def error(self, message):
        raise EdgevrError(f"{self.prog}: {message} (see `{self.prog} --help`)")


BIG = 2 ** 31 - 1  # the upper end of counts that have no natural one


@dataclass(frozen=True)
class Range:
    """A number flag: an argparse `type` (Range(int, 1)("0") raises ArgumentTypeError) and a value check."""

    kind: type  # int or float; floats must be finite
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False  # lo itself is outside

    def describe(self) -> str:
        what = "an integer" if self.kind is int else "a finite number"
        lo = None if self.lo is None else f"{self.lo:g}" if self.kind is float else str(self.lo)
        hi = None if self.hi in (None, BIG) else f"{self.hi:g}" if self.kind is float else str(self.hi)
        if lo is not None and hi is not None:
            return f"{what} in {'(' if self.lo_open else '['}{lo}, {hi}]"
        if lo is not None:
            return f"{what} {'>' if self.lo_open else '>='} {lo}"
        return what if hi is None else f"{what} <= {hi}"

    def problem(self, value) -> str | None:
        """None when value is in range, else what it must be."""
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) and (
            self.kind is float or isinstance(value, int)) and math.isfinite(value) and \
            (self.lo is None or (value > self.lo if self.lo_open else value >= self.lo)) and \
            (self.hi is None or value <= self.hi)
        return None if ok else f"must be {self.describe()}, got {value!r}"

    def __call__(self, text: str):
        try:
            value = self.kind(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"must be {self.describe()}, got {text!r}") from None
        bad = self.problem(value)
        if bad:
            raise argparse.ArgumentTypeError(bad)
        return value


POSITIVE_INT = Range(int, 1, BIG)
NONNEG_INT = Range(int, 0, BIG)
SEED = Range(int, 0, 2 ** 32 - 1)  # numpy's and python's seeds; torch adds offsets to it
TOKENS = Range(int, 1, 1 << 20)  # a token count (the model's context is checked once it is loaded)
FINITE = Range(float)
POSITIVE = Range(float, 0.0, None, lo_open=True)
NONNEG = Range(float, 0.0)
UNIT = Range(float, 0.0, 1.0)
DROPOUT = Range(float, 0.0, 0.999)
MAX_SIDE = 8192  # the largest WIDTH or HEIGHT a size flag takes


def _path_problem(path: Path, want_dir: bool) -> str | None:
    if want_dir and path.exists() and not path.is_dir():
        return "is a file, not a directory"
    if not want_dir and path.is_dir():
        return "is a directory, not a file"
    parent = path.parent
    if not want_dir and not parent.is_dir():
        return f"its folder {parent} does not exist" if not parent.exists() else f"{parent} is not a directory"
    above = path if want_dir else parent
    while not above.exists():
        above = above.parent
    if not above.is_dir():
        return f"{above} is a file, not a directory"
    if not os.access(above, os.W_OK | os.X_OK):
        return f"{above} is not writable"
    return None


def _path_type(want_dir: bool):
    def check(text: str) -> str:
        if not text:
            raise argparse.ArgumentTypeError("the path is empty")
        bad = _path_problem(Path(text), want_dir)
        if bad:
            raise argparse.ArgumentTypeError(f"{text}: {bad}")
        return text
    check.__name__ = "out_dir" if want_dir else "out_file"
    return check


out_dir = _path_type(True)  # an output directory: absent (created) or a directory; nothing on the way a file
out_file = _path_type(False)  # an output file: not a directory, its folder exists


def arg(help: str | None = None, *, choices=None, type=None, required: bool = False, cli: bool = True,
        range: tuple | None = None) -> dict:
    """Field metadata for add_fields: `field(default=..., metadata=arg("what it is", choices=...))`.
    range=(lo, hi) bounds a number field (None: unbounded on that side); `type` may also be a Range."""
    return {"cli": dict(help=help, choices=choices, type=type, required=required, cli=cli, range=range)}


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
        kind = field_range(f, hints[f.name]) or kind
        extra = {k: meta[k] for k in ("choices",) if meta.get(k) is not None}
        if meta.get("required"):
            extra["required"] = True
        else:
            extra["default"] = None if sparse else default
        p.add_argument(flag(f.name), dest=f.name, type=None if kind is str else kind, help=help, **extra)


def field_range(f, hint) -> Range | None:
    """The Range a number field is checked against: its arg(range=...) or Range type; any float is finite."""
    meta = f.metadata.get("cli", {})
    if isinstance(meta.get("type"), Range):
        return meta["type"]
    kind = _value_type(hint)
    if kind not in (int, float) or kind is bool:
        return None
    lo, hi = meta.get("range") or (None, None)
    return Range(kind, lo, hi) if (lo, hi) != (None, None) or kind is float else None


def check_fields(obj) -> None:
    """EdgevrError naming the flag of the first number field of the dataclass `obj` that is out of range."""
    hints = typing.get_type_hints(type(obj))
    for f in fields(obj):
        r, value = field_range(f, hints[f.name]), getattr(obj, f.name)
        if r is not None and value is not None:
            bad = r.problem(value)
            if bad:
                raise EdgevrError(f"{flag(f.name)} {bad}")


def from_args(cls, args: argparse.Namespace, base: dict | None = None, **override):
    """cls(...) from the field defaults, then `base`, then every flag in `args` that is not None, then override;
    every number field is range-checked (check_fields)."""
    names = {f.name for f in fields(cls)}
    values = {k: v for k, v in (base or {}).items() if k in names}
    values.update({k: v for k, v in vars(args).items() if k in names and v is not None})
    values.update(override)
    obj = cls(**values)
    check_fields(obj)
    return obj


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
        w, h = int(w), int(h)
    except ValueError:
        raise EdgevrError(f"expected WIDTHxHEIGHT, got {text!r}") from None
    if not (1 <= w <= MAX_SIDE and 1 <= h <= MAX_SIDE):
        raise EdgevrError(f"expected WIDTHxHEIGHT with sides in [1, {MAX_SIDE}], got {text!r}")
    return w, h


def size_type(text: str) -> tuple[int, int]:
    """parse_size as an argparse `type` (a bad value is argparse's usage error)."""
    try:
        return parse_size(text)
    except EdgevrError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def size_text(text: str) -> str:
    """size_type that keeps the text (a str field holding WIDTHxHEIGHT)."""
    size_type(text)
    return text


@dataclass(kw_only=True)
class ModelArgs:
    """The model and the loop's layout. Keyword-only, so a config inheriting it keeps its own positional fields."""

    model: str = field(default=DEFAULT_MODEL, metadata=arg("a preset name or a local checkpoint directory"))
    reasoner: str = field(default="auto", metadata=arg(
        "a trained reasoner directory, random:SEED (seeded, non-zero hint), init, none, or auto (a shipped model's "
        "trained reasoner, random:0 for a random preset; a checkpoint needs an explicit choice)"))
    order: str = field(default="image_first", metadata=arg(choices=ORDERS))
    pass2_layout: str | None = field(default=None, metadata=arg(
        "pass 2's layout: user_turn (both images in the user turn, the paper's) or suffix (the re-encoded image "
        "after the assistant cue); default user_turn, or an artifact's own for --backend onnx", choices=PASS2_LAYOUTS))
    ablation: str | None = field(default=None, metadata=arg(choices=ABLATIONS))
    dtype: str = field(default="fp32", metadata=arg(choices=DTYPES))
    quant: str = field(default="none", metadata=arg(
        "weights of the torch backend: bitsandbytes int8/nf4, or torch-int8 (torch dynamic int8 linears, CPU fp32)",
        choices=TORCH_QUANTS))
    seed: int = field(default=0, metadata=arg("weight seed of a preset", type=SEED))


def add_model_args(p: argparse.ArgumentParser, only=None) -> None:
    add_fields(p, ModelArgs, only=only)


def add_decode(p: argparse.ArgumentParser) -> None:
    """--decode: EngineSpec.decode (torch only; eager by default)."""
    p.add_argument("--decode", default="eager", choices=DECODES,
                   help="torch: the decode step; eager = transformers' forward; native = one fused kernel call over "
                        "the fp32 weights (CPU; edgevr.nativestep); compiled = one torch.compile'd graph (compiled "
                        "once per machine, cached under ~/.cache/edgevr/inductor; CUDA graphs on a GPU)")


def add_max_pixels(p: argparse.ArgumentParser, default=None) -> None:
    """--max-pixels: the image gate's pixel cap (edgevr.datasets.MAX_PIXELS, 40 MP) for this process."""
    p.add_argument("--max-pixels", type=Range(int, 1, 1 << 40), default=default,
                   help="refuse input images with more pixels than this (default 40000000)")

