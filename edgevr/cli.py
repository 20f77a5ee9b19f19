"""`edgevr run | bench | train | sweep | merge | eval | ablate | report | export | data | serve | bench-serve |
dora-node`."""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import os
import sys
import warnings
from pathlib import Path

from edgevr.cliargs import TOKENS, UNIT, Parser, add_decode, add_max_pixels, add_model_args
from edgevr.constants import DEFAULT_MODEL, SHIPPED_ARTIFACT
from edgevr.errors import EdgevrError

# Sub-command -> the module that adds it with add_parser(subparsers). Only the chosen command's module is
# imported (train/export pull in torch; `edgevr run --backend onnx` and `--help` should not wait for it).
COMMANDS = {"bench": "edgevr.bench", "train": "edgevr.train.cli", "sweep": "edgevr.train.cli",
            "merge": "edgevr.train.cli", "eval": "edgevr.eval.cli", "ablate": "edgevr.ablate",
            "report": "edgevr.report", "export": "edgevr.export.cli", "data": "edgevr.synth", "serve": "edgevr.serve",
            "bench-serve": "edgevr.serve.bench", "dora-node": "edgevr.dora_node"}


def add_run_parser(sub) -> None:
    p = sub.add_parser("run", help="answer one question about one image")
    add_model_args(p)
    add_decode(p)
    p.add_argument("--image", action="append", default=[],
                   help="an image file; repeat it for several images in one prompt (their order is kept)")
    p.add_argument("--video", action="append", default=[],
                   help="a frame file of one video, in order; repeat it (>= 2 frames, one size; Qwen2.5-VL only)")
    p.add_argument("--fps", type=float, default=2.0, help="--video: the frames' sampling rate")
    p.add_argument("--prompt", required=True)
    p.add_argument("--mode", default="loop", choices=["baseline", "naive", "loop", "adaptive"])
    p.add_argument("--tau", type=UNIT, default=0.9, help="adaptive: answer from pass 1 when p(first token) >= tau")
    p.add_argument("--max-new-tokens", type=TOKENS, default=32)
    p.add_argument("--backend", default=None, choices=["torch", "onnx"],
                   help="default: torch where it is installed, else onnx (the base install)")
    p.add_argument("--artifact", default=None,
                   help="artifact directory for --backend onnx (default: the shipped model's int8 artifact)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    add_constraint_args(p)
    add_max_pixels(p)
    p.set_defaults(func=cmd_run)


def add_constraint_args(p) -> None:
    """Structured output: at most one constraint (edgevr.constraint; needs the `structured` extra)."""
    g = p.add_mutually_exclusive_group()
    g.add_argument("--json-schema", metavar="FILE", help="answer JSON that validates against this JSON schema")
    g.add_argument("--regex", metavar="R", help="answer text that matches this regular expression")
    g.add_argument("--choice", metavar="A,B,C", help="answer exactly one of these comma-separated strings")
    g.add_argument("--grammar", metavar="FILE", help="answer text of this Lark (or GBNF) grammar")


def constraint_from_args(args):
    from edgevr.constraint import Constraint, schema_file

    if args.json_schema:
        return schema_file(args.json_schema)
    if args.regex is not None:
        return Constraint.regex(args.regex)
    if args.choice is not None:
        return Constraint.choice(args.choice.split(","))
    if args.grammar:
        path = Path(args.grammar)
        if not path.is_file():
            raise EdgevrError(f"{path}: no such grammar file")
        return Constraint.lark(path.read_text(encoding="utf-8"))
    return None


def cmd_run(args) -> int:
    from edgevr.datasets import apply_max_pixels, load_image

    apply_max_pixels(args)
    if bool(args.image) == bool(args.video):
        raise EdgevrError("pass --image FILE (repeatable) or --video FRAME (repeatable), not both" if args.image
                          else "pass --image FILE or --video FRAME")
    frames = [load_image(path) for path in args.image or args.video]
    image = frames[0] if len(frames) == 1 else frames
    if args.video:
        from edgevr.sequence import Video

        image = Video(frames, fps=args.fps)
    from edgevr.request import Request

    req = Request(args.prompt, args.mode, args.tau, args.max_new_tokens, constraint_from_args(args))  # checked once
    if args.backend is None:
        args.backend = default_backend()
    if args.backend == "onnx" and args.artifact is None and args.model == DEFAULT_MODEL:
        args.artifact, args.model = str(shipped_artifact()), DEFAULT_MODEL
        print(f"edgevr: the onnx backend answers with the shipped {DEFAULT_MODEL} int8 artifact ({args.artifact})",
              file=sys.stderr)
    if args.backend == "onnx" and args.video:
        raise EdgevrError("--backend onnx takes no video input (the deploy runtime runs images)")
    from edgevr.engine import EngineSpec, open_engine
    from edgevr.eval.engines import check_new_tokens

    baseline = args.mode == "baseline"  # the plain model runs no reasoner: none is resolved or demanded
    eng = open_engine(EngineSpec(
        backend=args.backend, model=args.model, artifact=args.artifact,
        reasoner=None if baseline and args.backend == "torch" else args.reasoner, order=args.order,
        ablation=args.ablation, pass2_layout=args.pass2_layout, dtype=args.dtype, quant=args.quant, seed=args.seed,
        device="auto" if args.backend == "onnx" else "cpu", decode=args.decode))
    check_new_tokens(eng, req.max_new_tokens)
    res = eng.answer_request(image, req)
    if args.json:
        d = eng.describe()
        print(json.dumps(dict(answer=res.answer, tokens=res.tokens, mode=res.mode, model=d["model"],
                              reasoner=d["reasoner"], order=d["order"], pass2_layout=d["pass2_layout"],
                              ablation=d["ablation"], notes=d["notes"],
                              images=0 if args.video else len(frames),
                              **({"video_frames": len(frames)} if args.video else {}),
                              skipped_pass2=res.skipped_pass2,
                              first_token_prob=res.first_token_prob,
                              finish_reason="stop" if res.tokens and res.tokens[-1] in eng.eos_ids else "length",
                              constraint=req.constraint and req.constraint.describe(),
                              timings_ms={k: round(v, 3) for k, v in res.timings_ms.items()})))
    else:
        print(printable(res.answer))
    return 0


def default_backend() -> str:
    """torch where it is installed, else the torch-free onnx runtime (the base install)."""
    return "torch" if importlib.util.find_spec("torch") is not None else "onnx"


def shipped_artifact() -> Path:
    d = Path(__file__).resolve().parent / "models" / DEFAULT_MODEL / SHIPPED_ARTIFACT
    if not (d / "manifest.json").is_file():
        raise EdgevrError(f"this install lacks the shipped artifact {d}; pass --artifact DIR (make one with "
                          f"`edgevr export`)")
    return d


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    parser = Parser(prog="edgevr", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    add_run_parser(sub)
    chosen = next((a for a in (argv or []) if not a.startswith("-")), None)
    names = [COMMANDS[chosen]] if chosen in COMMANDS else ([] if chosen == "run" else list(COMMANDS.values()))
    for name in dict.fromkeys(names):
        _add_parsers(sub, name)
    return parser


def _warn_one_line(message, category, filename, lineno, file=None, line=None):
    print(f"edgevr: warning: {message}", file=sys.stderr)


# --- the base install (no torch, no matplotlib): one line naming the extra, never a traceback ------------------
# Third-party modules that only the extras install -> the pip command that brings them.
EXTRAS = {m: "pip install 'edgevr[torch]'" for m in (
    "torch", "torchvision", "transformers", "peft", "accelerate", "safetensors", "onnx", "onnxscript", "matplotlib",
    "huggingface_hub")}
EXTRAS["bitsandbytes"] = "pip install 'edgevr[quant]'"
# (command, flag or None) -> a module it needs that the base install lacks, checked before any work starts.
NEEDS = {("bench", "--plot"): "matplotlib", ("report", None): "matplotlib", ("sweep", None): "matplotlib"}
# Control characters (C0, DEL, C1) and bidirectional overrides, escaped in plain-text output; \n and \t stay.
_CONTROL = {c for c in range(0x20) if c not in (0x09, 0x0A)} | set(range(0x7F, 0xA0)) | \
    set(range(0x202A, 0x202F)) | set(range(0x2066, 0x206A))
_ESCAPES = {c: (f"\\x{c:02x}" if c <= 0xFF else f"\\u{c:04x}") for c in _CONTROL}


def printable(text: str) -> str:
    """Text safe to print to a terminal: control bytes and bidi overrides as visible escapes (\\x1b, \\u202e)."""
    return text.translate(_ESCAPES)


def _missing_extra(e: ModuleNotFoundError) -> str | None:
    """The pip command for an optional dependency, or None for anything else (a real bug: keep the traceback)."""
    top = (e.name or "").split(".")[0]
    return EXTRAS.get(top)


def _command(argv: list[str]) -> str | None:
    return next((a for a in argv if not a.startswith("-")), None)


def _needs_extra_message(what: str, module: str, install: str, hint: str = "") -> str:
    return f"edgevr: error: {what} needs {module}, which this install lacks: {install}{hint}"


def _add_parsers(sub, module: str) -> None:
    """Add module's sub-commands; one whose module needs a missing extra gets a placeholder (listed by --help
    with the extra it needs; running it prints that line)."""
    try:
        importlib.import_module(module).add_parser(sub)
    except ModuleNotFoundError as e:
        install = _missing_extra(e)
        if install is None:
            raise
        for cmd in (c for c, m in COMMANDS.items() if m == module):
            sub.add_parser(cmd, help=f"(needs {install})", add_help=False)


def _preflight(argv: list[str]) -> str | None:
    """The one-line message for a command of the base install that needs an extra, before any work starts."""
    cmd = _command(argv)
    if cmd in COMMANDS:
        try:
            importlib.import_module(COMMANDS[cmd])
        except ModuleNotFoundError as e:
            install = _missing_extra(e)
            if install is None:
                raise
            return _needs_extra_message(f"`edgevr {cmd}`", e.name.split(".")[0], install)
    asks_help = any(a in ("-h", "--help") for a in argv)
    for (c, flag), module in NEEDS.items():
        if asks_help and flag is None:  # the help needs no extra
            continue
        if c == cmd and (flag is None or any(a == flag or a.startswith(flag + "=") for a in argv)):
            if importlib.util.find_spec(module) is None:
                return _needs_extra_message(f"`edgevr {cmd}{' ' + flag if flag else ''}`", module, EXTRAS[module])
    return None


def _has_surrogates(s: str) -> bool:
    return any(0xD800 <= ord(c) <= 0xDFFF for c in s)


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
    warnings.filterwarnings("ignore", category=FutureWarning)
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    warnings.showwarning = _warn_one_line
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv:  # bare `edgevr`: usage, without importing every command's module
        print(f"usage: edgevr [-h] {{{','.join(['run', *COMMANDS])}}} ...\n"
              f"edgevr: error: choose a command (`edgevr --help` describes them)", file=sys.stderr)
        return 2
    try:
        message = _preflight(argv)
        if message:
            print(message, file=sys.stderr)
            return 2
        args = build_parser(argv).parse_args(argv)  # bare `edgevr`: usage and exit 2 (argparse)
        args.command_line = "edgevr " + " ".join(argv)
        for key in ("prompt", "question"):  # undecodable bytes on the command line arrive as lone surrogates
            value = getattr(args, key, None)
            if isinstance(value, str) and _has_surrogates(value):
                raise EdgevrError(f"--{key} is not valid UTF-8 text")
        return int(args.func(args) or 0)
    except EdgevrError as e:
        print(f"edgevr: error: {printable(str(e))}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as e:  # an optional dependency imported on the way (e.g. `run` on the torch backend)
        install = _missing_extra(e)
        if install is None:
            raise
        cmd = _command(argv) or "this command"
        torch_side = e.name.split(".")[0] in ("torch", "transformers", "safetensors", "peft", "accelerate")
        hint = " (or run it torch-free: --backend onnx --artifact DIR)" if cmd == "run" and torch_side else ""
        print(_needs_extra_message(f"`edgevr {cmd}`", e.name.split(".")[0], install, hint), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("edgevr: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `edgevr ... | head`: the reader left; no traceback, and none at exit either
        sys.stdout = open(os.devnull, "w")
        return 141
