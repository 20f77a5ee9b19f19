"""ORT-CPU vs torch-CPU loop latency, artifact bytes for none/int8/int4, and accuracy drift, on the small preset.

    python benchmarks/bench_onnx.py [--model small-qwen2.5-vl] [--size 640x360] [--reps 5] [--out benchmarks/results]

Writes onnx.json and onnx.md into --out. Goals: ORT not slower than torch; int4 LLM weights <= 0.33x fp16.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from edgevr.backbones import load_backbone  # noqa: E402
from edgevr.benchlib import measure, noise  # noqa: E402
from edgevr.benchlib.env import fingerprint, software  # noqa: E402
from edgevr.engine import EngineSpec, open_engine  # noqa: E402
from edgevr.export import ExportConfig, export_artifact, fixture_image  # noqa: E402
from edgevr.reasoner import resolve_reasoner  # noqa: E402

PROMPT = "Is it safe for the robot to pass between the two people on the left?"
STAGES = ("vision", "pass1", "reasoner+reencode", "pass2", "decode")


def timed(fns: dict, reps: int) -> tuple[dict, dict]:
    """Median latency of each callable, one warm-up each, then interleaved rounds (edgevr bench's measurement),
    and every backend's per-round ratio against the first (torch) with its 95 % bootstrap interval."""
    run = measure.interleave(fns, warmup=1, reps=reps)
    out = {}
    for k, rs in run["reps"].items():
        s = measure.mode_summary(rs, 1)
        out[k] = dict(total_ms=s["latency_ms_p50"], total_ms_ci=s["latency_ms_ci"], reps_ms=s["reps_ms"],
                      stages_ms={st: s["stages_ms"].get(st, 0.0) for st in STAGES}, tokens=rs[-1]["token_ids"])
    first = next(iter(fns))
    ratios = measure.ratios(run["reps"], [(k, first) for k in fns if k != first])
    return out, {k: {x: v[x] for x in ("median", "ci", "rel_halfwidth", "n")} for k, v in ratios.items()}


def drift(ref, got) -> dict:
    """got decoded teacher-forced on ref's tokens: every step has the same prefix."""
    dl = max(float(np.abs(g - r.numpy()).max()) for g, r in zip(got.logits, ref.logits))
    rel = max(float(np.linalg.norm(g - r.numpy()) / np.linalg.norm(r.numpy())) for g, r in zip(got.logits, ref.logits))
    return dict(max_dlogits=dl, max_rel_dlogits=rel,
                token_agreement=float(np.mean([a == b for a, b in zip(got.tokens, ref.tokens)])))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="small-qwen2.5-vl")
    ap.add_argument("--size", default="640x360")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--tokens", type=int, default=16)
    ap.add_argument("--threads", type=int, default=0, help="torch and ORT intra-op threads (0: library default)")
    ap.add_argument("--quants", default="none,int8,int4")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results"))
    args = ap.parse_args(argv)
    w, h = (int(x) for x in args.size.split("x"))
    if args.threads:
        torch.set_num_threads(args.threads)
    bb = load_backbone(args.model)
    reasoner = resolve_reasoner("random:0", bb)
    frame = fixture_image((w, h), seed=11)
    torch_eng = open_engine(EngineSpec(reasoner=None, keep_logits=True), bb=bb, reasoner=reasoner)
    ref = torch_eng.answer(frame, PROMPT, mode="loop", max_new_tokens=args.tokens)
    report = dict(model=args.model, frame=[w, h], image_tokens=bb.preprocess(frame).n_tokens, tokens=args.tokens,
                  threads=args.threads or torch.get_num_threads(), cpu_count=os.cpu_count(),
                  load_average=os.getloadavg(), fingerprint=fingerprint("cpu"), software=software(), onnx={})
    before = noise.sample(1.0)
    torch_eng.keep_logits = False
    runners = {"torch": lambda: torch_eng.answer(frame, PROMPT, mode="loop", max_new_tokens=args.tokens)}
    with tempfile.TemporaryDirectory() as tmp:
        for q in args.quants.split(","):
            out = Path(tmp) / q
            t = time.perf_counter()
            m = export_artifact(ExportConfig(model=args.model, out=str(out), quant=q, min_agreement=0.0), bb=bb,
                                reasoner=reasoner, progress=False)
            export_s = time.perf_counter() - t
            dep = open_engine(EngineSpec(backend="onnx", artifact=str(out), device="cpu", threads=args.threads,
                                         keep_logits=True))
            got = dep.answer(frame, PROMPT, mode="loop", force_tokens=ref.tokens)
            dep.keep_logits = False
            runners[q] = lambda dep=dep: dep.answer(frame, PROMPT, mode="loop", max_new_tokens=args.tokens)
            b = m["quantization"]["bytes"]
            report["onnx"][q] = dict(
                export_s=export_s, drift_640x360=drift(ref, got), validation={k: m["validation"][k] for k in (
                    "max_dlogits", "max_rel_dlogits", "token_agreement", "exact_tokens", "passed")},
                bytes=dict(llm=b["llm"], llm_fp16=b["llm_fp16"], llm_ratio_vs_fp16=b["llm_ratio_vs_fp16"],
                           quantized=b["decoder"]["quantized"], quantized_fp16=b["decoder"]["quantized_fp16"],
                           quantized_ratio_vs_fp16=b["quantized_ratio_vs_fp16"], vision=b["vision"]["total"],
                           files=sum(b["files"].values())))
        window = noise.CpuWindow().start()
        lat, ratios = timed(runners, args.reps)
        during = window.stop()
    report["torch"] = lat.pop("torch")
    for q, v in lat.items():
        report["onnx"][q]["latency"] = v
    report["load_average_after"] = os.getloadavg()
    report["ratios_vs_torch"] = ratios
    report["noise"] = dict(noise.assess(before, during, noise.sample(1.0), ratios), before=before, during=during)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "onnx.json").write_text(json.dumps(report, indent=2) + "\n")
    md = markdown(report)
    (out / "onnx.md").write_text(md)
    print(md)
    return 0


def markdown(r: dict) -> str:
    t = r["torch"]
    lines = [f"# ORT vs torch, {r['model']} at {r['frame'][0]}x{r['frame'][1]} ({r['image_tokens']} image tokens, "
             f"{r['tokens']} new tokens, {r['threads']} threads, {r['cpu_count']} CPUs, load average "
             f"{r['load_average'][0]:.1f} before / {r['load_average_after'][0]:.1f} after)", ""]
    if (r.get("noise") or {}).get("warning"):
        lines += [r["noise"]["warning"], ""]
    lines += ["| backend | total ms | " + " | ".join(STAGES) + " | tokens = torch |",
             "|---|---:|" + "---:|" * len(STAGES) + "---|",
             f"| torch fp32 | {t['total_ms']:.1f} | " + " | ".join(f"{t['stages_ms'][s]:.1f}" for s in STAGES)
             + " | - |"]
    for q, o in r["onnx"].items():
        lat = o["latency"]
        rt = (r.get("ratios_vs_torch") or {}).get(f"{q}/torch")
        vs = f" ({rt['median']:.2f}x torch [{rt['ci'][0]:.2f}, {rt['ci'][1]:.2f}])" if rt else ""
        lines.append(f"| ORT {q} | {lat['total_ms']:.1f}{vs} | "
                     + " | ".join(f"{lat['stages_ms'][s]:.1f}" for s in STAGES)
                     + f" | {lat['tokens'] == t['tokens']} |")
    lines += ["", "| artifact | LLM MiB | x fp16 (LLM) | quantised MatMul weights x fp16 | vision MiB | "
                  "max abs dlogits | max rel dlogits | token agreement |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for q, o in r["onnx"].items():
        b, d = o["bytes"], o["drift_640x360"]
        qr = "-" if b["quantized_ratio_vs_fp16"] is None else f"{b['quantized_ratio_vs_fp16']:.3f}"
        lines.append(f"| {q} | {b['llm'] / 2**20:.1f} | {b['llm_ratio_vs_fp16']:.3f} | {qr} | "
                     f"{b['vision'] / 2**20:.1f} | {d['max_dlogits']:.2e} | {d['max_rel_dlogits']:.2e} | "
                     f"{d['token_agreement']:.2f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
