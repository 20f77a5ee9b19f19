"""`edgevr eval`: flags from the EvalConfig fields (edgevr.cliargs)."""

from __future__ import annotations

import argparse

from edgevr.cliargs import add_fields, from_args, out_dir, out_file
from edgevr.eval.config import EvalConfig
from edgevr.eval.runner import format_summary, run_eval


def add_data_args(p: argparse.ArgumentParser) -> None:
    """Everything of an eval run except the mode and the output (shared with `edgevr ablate`)."""
    add_fields(p, EvalConfig, exclude=("mode",))
    p.add_argument("--resume", action="store_true", help="continue the records in --out")


def cmd_eval(args) -> int:
    s = run_eval(from_args(EvalConfig, args, out=args.out or ""), resume=args.resume, json_path=args.json)
    print(format_summary(s))
    print(f"records: {s['records']}")
    return 0


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("eval", help="run a robotics task: intentions, mementos or navigation")
    add_data_args(p)
    add_fields(p, EvalConfig, only=("mode",))
    p.add_argument("--out", default=None, type=out_dir, help="run directory (default runs/TASK/MODEL-MODE...)")
    p.add_argument("--json", default=None, type=out_file, help="also write the summary to this file")
    p.set_defaults(func=cmd_eval)
