"""`edgevr run | bench | train | sweep | merge | eval | ablate | report | export | data`."""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
import warnings

from edgevr.cliargs import add_model_args
from edgevr.errors import EdgevrError

# Sub-command -> the module that adds it with add_parser(subparsers). Only the chosen command's module is
# imported (train/export pull in torch; `edgevr run --backend onnx` and `--help` should not wait for it).
COMMANDS = {"bench": "edgevr.bench", "train": "edgevr.train.cli", "sweep": "edgevr.train.cli",
            "merge": "edgevr.train.cli", "eval": "edgevr.eval.cli", "ablate": "edgevr.ablate",
            "report": "edgevr.report", "export": "edgevr.export", "data": "edgevr.synth", "serve": "edgevr.serve",
            "dora-node": "edgevr.dora_node"}


def add_run_parser(sub) -> None:
    p = sub.add_parser("run", help="answer one question about one image")
    add_model_args(p)
    p.add_argument("--image", required=True)
    p.add_argument("--prompt", required=True)
    p.add_argument("--mode", default="loop", choices=["baseline", "naive", "loop", "adaptive"])
    p.add_argument("--tau", type=float, default=0.9, help="adaptive: answer from pass 1 when p(first token) >= tau")
    p.add_argument("--max-new-tokens", type=int, default=32)
    p.add_argument("--backend", default="torch", choices=["torch", "onnx"])
    p.add_argument("--artifact", default=None, help="artifact directory for --backend onnx")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_run)


def cmd_run(args) -> int:
    from edgevr.datasets import load_image

    image = load_image(args.image)
    if not args.prompt.strip():
        raise EdgevrError("the prompt is empty")
    if args.backend == "onnx":
        from edgevr.deploy import load_manifest, run_artifact

        res = run_artifact(args.artifact, image, args.prompt, mode=args.mode, tau=args.tau,
                           max_new_tokens=args.max_new_tokens)
        manifest = load_manifest(args.artifact)
        model, reasoner = args.artifact, "artifact"
        args.order, args.ablation = manifest.get("order", args.order), manifest.get("ablation", args.ablation)
    else:
        from edgevr.runtime import Engine

        eng = Engine.load(args.model, reasoner=args.reasoner, dtype=args.dtype, order=args.order,
                          ablation=args.ablation, quant=args.quant, seed=args.seed)
        res = eng.answer(image, args.prompt, mode=args.mode, tau=args.tau, max_new_tokens=args.max_new_tokens)
        model, reasoner = args.model, args.reasoner
    if args.json:
        print(json.dumps(dict(answer=res.answer, tokens=res.tokens, mode=res.mode, model=model, reasoner=reasoner,
                              order=args.order, ablation=args.ablation, skipped_pass2=res.skipped_pass2,
                              first_token_prob=res.first_token_prob,
                              timings_ms={k: round(v, 3) for k, v in res.timings_ms.items()})))
    else:
        print(res.answer)
    return 0


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="edgevr", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    add_run_parser(sub)
    chosen = next((a for a in (argv or []) if not a.startswith("-")), None)
    names = [COMMANDS[chosen]] if chosen in COMMANDS else ([] if chosen == "run" else list(COMMANDS.values()))
    for name in dict.fromkeys(names):
        importlib.import_module(name).add_parser(sub)
    return parser


def _warn_one_line(message, category, filename, lineno, file=None, line=None):
    print(f"edgevr: warning: {message}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
    warnings.filterwarnings("ignore", category=FutureWarning)
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    warnings.showwarning = _warn_one_line
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser(argv).parse_args(argv)
    args.command_line = "edgevr " + " ".join(argv)
    try:
        return int(args.func(args) or 0)
    except EdgevrError as e:
        print(f"edgevr: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("edgevr: interrupted", file=sys.stderr)
        return 130
