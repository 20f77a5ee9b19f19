"""`edgevr ablate`: every row of report.ROWS (the paper's Table 2 and the baselines it tried) as an eval run
on one model, loaded once, into OUT/<row.key>/, with the table as ablation.md and ablation.json."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

from edgevr.cliargs import from_args, out_dir
from edgevr.errors import EdgevrError
from edgevr.eval import EvalConfig, check_config, run_eval, torch_engine
from edgevr.eval.cli import add_data_args
from edgevr.report import COLUMNS, ROWS, Row, fmt, markdown_table


def run_ablation(cfg: EvalConfig, rows: list[Row] = ROWS, no_mlp_reasoner: str | None = None,
                 resume: bool = False, progress: bool = True) -> tuple[Path, list[dict]]:
    from edgevr.backbones import load_backbone

    if cfg.backend != "torch":
        raise EdgevrError("ablate runs on the torch backend (an ONNX artifact has one layout built in)")
    no_mlp_reasoner = no_mlp_reasoner or cfg.reasoner
    if any(r.ablation == "no_mlp" for r in rows) and not no_mlp_reasoner.startswith(("random:", "init", "auto")):
        raise EdgevrError("the no-MLP row needs a reasoner trained without the gated MLP: pass --no-mlp-reasoner "
                          "DIR, or leave the row out with --rows")
    out = Path(cfg.out or f"runs/ablate/{cfg.task}-{Path(cfg.model).name}")
    check_config(replace(cfg, out=str(out)))
    bb = load_backbone(cfg.model, dtype=cfg.dtype, seed=cfg.seed, quant=cfg.quant)
    table = []
    for row in rows:
        rc = replace(cfg, mode=row.mode, order=row.order, ablation=row.ablation, out=str(out / row.key),
                     reasoner=no_mlp_reasoner if row.ablation == "no_mlp" else cfg.reasoner)
        s = run_eval(rc, resume=resume, engine=torch_engine(rc, bb), progress=progress)
        table.append({"row": row.key, "name": row.name, "group": row.group, "mode": row.mode, "order": row.order,
                      "ablation": row.ablation, "summary": s})
    metrics = COLUMNS[cfg.task]
    md = markdown_table(["row", "mode", "order", "ablation", "n"] + [m[1] for m in metrics],
                        [[t["name"], t["mode"], t["order"], t["ablation"] or "-", str(t["summary"]["n"])]
                         + [fmt(t["summary"].get(k), f) for k, _, f in metrics] for t in table])
    (out / "ablation.md").write_text(f"# Ablations: {cfg.task} on {cfg.model}\n\n" + md + "\n")
    (out / "ablation.json").write_text(json.dumps({"task": cfg.task, "model": cfg.model, "rows": table},
                                                  indent=2) + "\n")
    return out, table


def pick_rows(spec: str | None) -> list[Row]:
    """The rows named in a comma-separated --rows value, in ROWS order (all of them for None)."""
    if not spec:
        return ROWS
    keys = [r.key for r in ROWS]
    wanted = [k.strip() for k in spec.split(",") if k.strip()]
    unknown = [k for k in wanted if k not in keys]
    if unknown:
        raise EdgevrError(f"--rows: unknown row(s) {', '.join(unknown)}; rows are {', '.join(keys)}")
    return [r for r in ROWS if r.key in wanted]


def cmd_ablate(args) -> int:
    rows = pick_rows(args.rows)
    cfg = from_args(EvalConfig, args, out=args.out or "")
    out, _ = run_ablation(cfg, rows, no_mlp_reasoner=args.no_mlp_reasoner, resume=args.resume)
    print((out / "ablation.md").read_text())
    return 0


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("ablate", help="the paper's ablation rows (Table 2) on one model")
    add_data_args(p)
    p.add_argument("--rows", default=None, help="comma-separated subset of: " + ", ".join(r.key for r in ROWS))
    p.add_argument("--no-mlp-reasoner", default=None,
                   help="reasoner of the no-MLP row, trained without the gated MLP "
                        "(default: --reasoner if random:, init or auto)")
    p.add_argument("--out", default=None, type=out_dir, help="directory of the row runs and the table")
    p.set_defaults(func=cmd_ablate, mode="loop", json=None)
