"""`edgevr train | sweep | merge`: flags from TrainConfig / SweepConfig fields, over an optional JSON --config."""

from __future__ import annotations

import json
import os
from pathlib import Path

from edgevr.cliargs import UNIT, add_fields, from_args, out_dir, read_config
from edgevr.errors import EdgevrError
from edgevr.train.config import SweepConfig, TrainConfig


def _rank0() -> bool:
    return int(os.environ.get("RANK", "0")) == 0


def cmd_train(args) -> int:
    from edgevr.train.trainer import train

    cfg = from_args(TrainConfig, args, read_config(args.config, TrainConfig))
    summary = train(cfg)
    if _rank0():
        keys = ("steps", "val_loss", "val_mcq_acc", "skipped_rows", "rank_max_abs_diff")
        saved = "model" if cfg.plain_adapter else "reasoner"
        print(json.dumps({k: summary[k] for k in keys if k in summary} | {
            "loss": summary["final"].get("loss"), saved: str(Path(summary["out"]) / saved)}))
    return 0


def cmd_sweep(args) -> int:
    from edgevr.train.sweep import sweep

    raw = read_config(args.config, TrainConfig, SweepConfig)
    cfg = from_args(TrainConfig, args, raw)
    res = sweep(cfg, from_args(SweepConfig, args, raw))
    if _rank0():
        print((Path(cfg.out) / "sweep.md").read_text(), end="")
        print(f"merged reasoner: {res.get('merged')}")
    return 0


def cmd_merge(args) -> int:
    from edgevr.train.sweep import merge

    if not 0.0 <= args.alpha <= 1.0:
        raise EdgevrError(f"merge: --alpha must be in [0, 1], got {args.alpha}")
    print(merge(args.a, args.b, args.out, args.alpha))
    return 0


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("train", help="train the reasoner (stage 1), reasoner + LoRA (stage 2) or the "
                                          "plain+adapter control (--plain-adapter)")
    p.add_argument("--config", default=None, help="JSON file of TrainConfig fields; flags override it")
    add_fields(p, TrainConfig, sparse=True)
    p.set_defaults(func=cmd_train)

    s = subparsers.add_parser("sweep", help="the paper's learning-rate sweep, top-2 merge")
    s.add_argument("--config", default=None, help="JSON file of TrainConfig and sweep fields")
    add_fields(s, TrainConfig, sparse=True)
    add_fields(s, SweepConfig, sparse=True)
    s.set_defaults(func=cmd_sweep)

    m = subparsers.add_parser("merge", help="linear interpolation of two reasoner directories: alpha*A + (1-alpha)*B")
    m.add_argument("a")
    m.add_argument("b")
    m.add_argument("--alpha", type=UNIT, default=0.5)
    m.add_argument("--out", required=True, type=out_dir)
    m.set_defaults(func=cmd_merge)
