"""Quantisation measured on answers: the mini-social loop exported fp32, int8 and int4 (vision tower quantised and
not), each artifact's intention-MCQ accuracy on the held-out test split of bench_mini.py (synth seed 900), its
agreement with the fp32 artifact's answers, and the export gate's fixture token agreement. With --write-gate the
measured agreements calibrate the export gate's token-agreement floor of this model (its gate.json).

    python benchmarks/bench_mini_quant.py --n 1000 --hard --out runs/mini-quant \
        --json benchmarks/results/mini_quant_hard.json
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_mini import open_split, paired_diff, records, split_parser, wilson, write_results  # noqa: E402

VARIANTS = [  # (key, quant, vision_quant)
    ("fp32", "none", "none"),
    ("int8", "int8", "none"),
    ("int8-vision", "int8", "int8"),
    ("int4", "int4", "none"),
    ("int4-vision", "int4", "int8"),
]


def export(model: str, key: str, quant: str, vision: str, out: Path, calibrating: bool) -> dict:
    """The artifact (kept even when outside the gate: the gate's report is part of what is measured)."""
    from edgevr.export import ExportConfig, export_artifact
    from edgevr.export.config import GateFailed

    if (out / "manifest.json").is_file():
        return json.loads((out / "manifest.json").read_text())
    floor = {"min_agreement": 0.0, "max_rel_dlogits": math.inf} if calibrating else {}  # measure, don't refuse
    cfg = ExportConfig(model=model, reasoner="auto", out=str(out), quant=quant, vision_quant=vision, force=True,
                       **floor)
    try:
        return export_artifact(cfg, progress=False)
    except GateFailed as e:
        print(f"bench_mini_quant: {key}: {e}", file=sys.stderr)
        return json.loads((out / "manifest.json").read_text())


def main(argv=None) -> int:
    ap = split_parser(__doc__.splitlines()[0], "runs/mini-quant")
    ap.add_argument("--variants", default=",".join(k for k, _, _ in VARIANTS))
    ap.add_argument("--write-gate", action="store_true", help="write the calibrated floors into the model's gate.json")
    args = ap.parse_args(argv)
    from edgevr.benchlib.env import machine_info
    from edgevr.eval import EvalConfig, run_eval
    from edgevr.export.config import SCENE_FIXTURES, gate_file
    from edgevr.export.gate import calibrated_floor

    t0 = time.time()
    out, test, (w, h) = open_split(args)
    wanted = [v for v in VARIANTS if v[0] in args.variants.split(",")]
    gf = gate_file(args.model)
    if args.write_gate and not gf.is_file():  # calibrate on the scene fixtures the gate will then run
        gf.write_text(json.dumps({"fixtures": SCENE_FIXTURES}, indent=1) + "\n")
    rows, recs = [], {}
    for key, quant, vision in wanted:
        art = out / "artifacts" / key
        m = export(args.model, key, quant, vision, art, args.write_gate)
        cfg = EvalConfig(task="intentions", model=args.model, backend="onnx", artifact=str(art), data=str(test),
                         max_new_tokens=args.max_new_tokens, mode="loop", out=str(out / "eval" / key))
        s = run_eval(cfg, resume=True, progress=sys.stderr.isatty())
        recs[key] = records(out / "eval" / key)
        v = m["validation"]
        rows.append({"variant": key, "quant": quant, "vision_quant": vision, "summary_accuracy": s["accuracy"],
                     "mean_latency_ms": round(s["mean_latency_ms"], 1), "artifact_mb": round(sum(
                         f.stat().st_size for f in art.rglob("*") if f.is_file()) / 1e6, 2),
                     "gate": {k: v.get(k) for k in ("token_agreement", "max_rel_dlogits", "image_embeds_rel",
                                                     "exact_tokens", "passed", "failures", "fixtures")}})
    ids = sorted(set.intersection(*(set(r) for r in recs.values())))
    ref = "fp32" if "fp32" in recs else wanted[0][0]
    for row in rows:
        r = recs[row["variant"]]
        c = np.array([r[i]["correct"] for i in ids])
        same = np.array([r[i]["parsed"] == recs[ref][i]["parsed"] for i in ids])
        row.update(n=int(c.size), accuracy=round(float(c.mean()), 4), ci=wilson(int(c.sum()), int(c.size)),
                   answer_agreement_with_fp32=round(float(same.mean()), 4),
                   vs_fp32=paired_diff(np.array([recs[ref][i]["correct"] for i in ids]), c)
                   if row["variant"] != ref else None)
    report = {"model": args.model, "split": {"hard": args.hard, "synth_seed": 900, "n": args.n, "size": [w, h]},
              "max_new_tokens": args.max_new_tokens, "mode": "loop (onnx backend)", "rows": rows}
    if args.write_gate:
        floors = calibrated_floor({r["variant"]: r for r in rows})
        g = json.loads(gf.read_text()) if gf.is_file() else {}
        g.update(floors)
        g["calibration"] = {"command": " ".join(["python", "benchmarks/bench_mini_quant.py", *sys.argv[1:]]),
                            "rows": {r["variant"]: {"gate_token_agreement": r["gate"]["token_agreement"],
                                                    "answer_agreement_with_fp32": r["answer_agreement_with_fp32"]}
                                     for r in rows}}
        gf.write_text(json.dumps(g, indent=1) + "\n")
        report["gate_written"] = {"file": str(gf), **floors}
    report["machine"] = machine_info("cpu")
    report["wall_s"] = round(time.time() - t0, 1)
    write_results(args.json, report, markdown(report))
    return 0


def markdown(r: dict) -> str:
    sp = r["split"]
    lines = [f"# {r['model']}: quantised exports on the {'hard' if sp['hard'] else 'default'} intention split "
             f"(synth seed {sp['synth_seed']}, n={sp['n']}, loop, onnx backend)", "",
             "| variant | LLM | vision | accuracy [95% CI] | vs fp32, paired [95% CI] | answers = fp32's | "
             "gate token agreement | artifact MB | mean latency ms |", "|---|---|---|---|---|---|---|---|---|"]
    for x in r["rows"]:
        vs = "-" if x["vs_fp32"] is None else (f"{x['vs_fp32']['diff']:+.3f} [{x['vs_fp32']['ci'][0]:+.3f}, "
                                               f"{x['vs_fp32']['ci'][1]:+.3f}]")
        lines.append(f"| {x['variant']} | {x['quant']} | {x['vision_quant']} | {x['accuracy']:.3f} "
                     f"[{x['ci'][0]:.3f}, {x['ci'][1]:.3f}] | {vs} | {x['answer_agreement_with_fp32']:.3f} | "
                     f"{x['gate']['token_agreement']:.3f} | {x['artifact_mb']} | {x['mean_latency_ms']} |")
    if "gate_written" in r:
        g = r["gate_written"]
        lines += ["", f"Calibrated gate floors written to {g['file']}: "
                  + ", ".join(f"{q} min token agreement {g[q]['min_agreement']:.3f}" for q in ("int8", "int4")
                              if q in g)]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
