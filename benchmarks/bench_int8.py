"""Which int8 export is fast on this CPU: ORT loop latency, bytes and drift against fp32 for each int8 variant.

    python benchmarks/bench_int8.py [--model small-qwen2.5-vl] [--size 640x360] [--reps 3] [--tokens 16]
                                    [--variants fp32,nbits-acc0,nbits-acc4,dynamic,...] [--out benchmarks/results]

Variants (LLM decoder / vision tower):
  fp32             no quantisation (the reference ORT artifact)
  nbits-acc0       8-bit MatMulNBits, accuracy_level 0 (ORT default: fp32 compute, weights dequantised)
  nbits-acc4       8-bit MatMulNBits, accuracy_level 4 (int8 activations, integer dot products)
  dynamic          quantize_dynamic QInt8 MatMul (per-channel weights, activations quantised per call)
  dynamic-u8       the same with QUInt8 weights (MLAS u8 x u8: no int16 saturation on CPUs without VNNI)
  dynamic-rr       QInt8 with reduce_range (7-bit weights, ORT's other remedy for non-VNNI CPUs)
  *+vision         the same quantisation applied to the vision tower too
    python benchmarks/bench_int8.py --torch [QUANTS] [--reps 3] [--tag torch_cpu]   # the torch backend's --quant

With --torch: the torch loop with each --quant of edgevr.constants.TORCH_QUANTS (fp32, bitsandbytes int8/nf4,
torch's dynamic int8), same seeded weights and reasoner, against fp32: loop latency, and token agreement / max
|dlogits| teacher-forced on fp32's tokens on the export gate's fixtures and on the frame. Writes int8_<tag>.json.

Every variant is exported from the same backbone and reasoner, validated by the export gate on the fixtures
(token agreement, max |dlogits| vs the torch fp32 loop), and timed interleaved (A B C A B C ...) in one run, so
ratios come from one moment of a shared machine. Writes int8_<machine>.json and int8_<machine>.md into --out.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
os.environ.setdefault("HF_HUB_OFFLINE", "1")

VARIANTS = {  # every field explicit: ExportConfig's int8 defaults are the pick of this benchmark
    "fp32": dict(quant="none", vision_quant="none"),
    "nbits-acc0": dict(quant="int8", int8_method="nbits", accuracy_level=0, vision_quant="none"),
    "nbits-acc4": dict(quant="int8", int8_method="nbits", accuracy_level=4, vision_quant="none"),
    "dynamic": dict(quant="int8", int8_method="dynamic", int8_weight_type="s8", vision_quant="none"),
    "dynamic-u8": dict(quant="int8", int8_method="dynamic", int8_weight_type="u8", vision_quant="none"),
    "dynamic-rr": dict(quant="int8", int8_method="dynamic", int8_weight_type="s8", int8_reduce_range=True,
                       vision_quant="none"),
    "nbits-acc4+vision": dict(quant="int8", int8_method="nbits", accuracy_level=4, vision_quant="int8"),
    "dynamic+vision": dict(quant="int8", int8_method="dynamic", int8_weight_type="s8", vision_quant="int8"),
    "dynamic-u8+vision": dict(quant="int8", int8_method="dynamic", int8_weight_type="u8", vision_quant="int8"),
}
DEFAULT_VARIANTS = ",".join(VARIANTS)


def machine() -> dict:
    """The CPU named from /proc/cpuinfo (model, SIMD flags that matter for int8/bf16), threads and load."""
    from edgevr.hw import cpu_info

    info = cpu_info()
    return dict(cpu=info["model"], flags=info["flags"], cpu_count=os.cpu_count(), platform=platform.platform(),
                python=platform.python_version())


def main(argv=None) -> int:
    import numpy as np
    import onnxruntime as ort
    import torch

    from bench_onnx import PROMPT, drift, timed
    from edgevr.backbones import load_backbone
    from edgevr.engine import EngineSpec, open_engine
    from edgevr.export import ExportConfig, export_artifact, fixture_image
    from edgevr.reasoner import resolve_reasoner
    from edgevr.constants import TORCH_QUANTS

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="small-qwen2.5-vl")
    ap.add_argument("--size", default="640x360")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--tokens", type=int, default=16)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--variants", default=DEFAULT_VARIANTS)
    ap.add_argument("--torch", nargs="?", const=",".join(TORCH_QUANTS), default=None, metavar="QUANTS",
                    help="compare the torch backend's --quant choices instead (default: all of them)")
    ap.add_argument("--tag", default="cpu", help="file name suffix: int8_<tag>.json")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results"))
    args = ap.parse_args(argv)
    if args.torch is not None:
        return torch_main(args, argv)
    names = args.variants.split(",")
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        ap.error(f"unknown variant(s) {', '.join(unknown)}; use {DEFAULT_VARIANTS}")
    w, h = (int(x) for x in args.size.split("x"))
    if args.threads:
        torch.set_num_threads(args.threads)
    bb = load_backbone(args.model)
    reasoner = resolve_reasoner("random:0", bb)
    frame = fixture_image((w, h), seed=11)
    ref = open_engine(EngineSpec(reasoner=None, keep_logits=True), bb=bb, reasoner=reasoner).answer(frame, PROMPT, mode="loop", max_new_tokens=args.tokens)
    report = dict(model=args.model, frame=[w, h], image_tokens=bb.preprocess(frame).n_tokens, tokens=args.tokens,
                  machine=machine(), onnxruntime=ort.__version__, torch=torch.__version__,
                  threads=args.threads or torch.get_num_threads(), load_average=os.getloadavg(), variants={},
                  command="python benchmarks/bench_int8.py " + " ".join(argv if argv is not None else sys.argv[1:]))
    runners = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            kw = VARIANTS[name]
            out = Path(tmp) / name.replace("+", "_")
            t = time.perf_counter()
            m = export_artifact(ExportConfig(model=args.model, out=str(out), min_agreement=0.0, max_rel_dlogits=1.0,
                                             max_image_rel=1.0, **kw), bb=bb, reasoner=reasoner, progress=False)
            export_s = time.perf_counter() - t
            dep = open_engine(EngineSpec(backend="onnx", artifact=str(out), device="cpu", threads=args.threads,
                                         keep_logits=True))
            forced = dep.answer(frame, PROMPT, mode="loop", force_tokens=ref.tokens)
            dep.keep_logits = False
            free = dep.answer(frame, PROMPT, mode="loop", max_new_tokens=args.tokens)
            runners[name] = lambda dep=dep: dep.answer(frame, PROMPT, mode="loop", max_new_tokens=args.tokens)
            b, v = m["quantization"]["bytes"], m["validation"]
            report["variants"][name] = dict(
                config=kw, export_s=export_s,
                frame_drift=drift(ref, forced),
                frame_free_running_agreement=float(np.mean([a == b for a, b in zip(free.tokens, ref.tokens)]))
                if len(free.tokens) == len(ref.tokens) else
                float(sum(a == b for a, b in zip(free.tokens, ref.tokens)) / max(len(ref.tokens), 1)),
                fixtures={k: v[k] for k in ("max_dlogits", "max_rel_dlogits", "token_agreement", "exact_tokens",
                                            "image_embeds_rel", "reencoded_rel")},
                bytes=dict(llm=b["llm"], llm_ratio_vs_fp16=b["llm_ratio_vs_fp16"], decoder=b["decoder"]["total"],
                           vision=b["vision"]["total"], files=sum(b["files"].values())))
        lat, _ = timed(runners, args.reps)
    for name, v in lat.items():
        report["variants"][name]["latency"] = dict(total_ms=v["total_ms"], stages_ms=v["stages_ms"])
    report["load_average_after"] = os.getloadavg()
    if "fp32" in lat:
        base = lat["fp32"]["total_ms"]
        for name in lat:
            report["variants"][name]["x_fp32"] = lat[name]["total_ms"] / base
            report["variants"][name]["decode_x_fp32"] = (lat[name]["stages_ms"]["decode"]
                                                         / max(lat["fp32"]["stages_ms"]["decode"], 1e-9))
    report["best_int8"] = best(report)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"int8_{args.tag}.json").write_text(json.dumps(report, indent=2) + "\n")
    md = markdown(report)
    (out / f"int8_{args.tag}.md").write_text(md)
    print(md)
    return 0


def torch_main(args, argv) -> int:
    """The torch backend's quantisations against fp32 (module docstring)."""
    import numpy as np
    import torch

    from bench_onnx import PROMPT, STAGES, timed
    from edgevr.backbones import load_backbone
    from edgevr.constants import TORCH_QUANTS
    from edgevr.export import fixture_image
    from edgevr.engine import EngineSpec, open_engine
    from edgevr.export.config import FIXTURES

    if args.threads:
        torch.set_num_threads(args.threads)
    w, h = (int(x) for x in args.size.split("x"))
    cases = [(fixture_image(size, seed=i), prompt, 8) for i, (size, prompt) in enumerate(FIXTURES)]
    frame = fixture_image((w, h), seed=11)
    quants = ["none"] + [q for q in args.torch.split(",") if q != "none"]
    bad = [q for q in quants if q not in TORCH_QUANTS]
    if bad:
        raise SystemExit(f"unknown --torch quant(s) {', '.join(bad)}; use {', '.join(TORCH_QUANTS)}")
    engines = {}
    for q in quants:
        bb = load_backbone(args.model, quant=q)
        engines[q] = open_engine(EngineSpec(reasoner="random:0", keep_logits=True), bb=bb)

    def answer(eng, img, prompt, n, forced=None):
        return eng.answer(img, prompt, mode="loop", max_new_tokens=n, force_tokens=forced)

    refs = [answer(engines["none"], *c) for c in cases + [(frame, PROMPT, args.tokens)]]
    report = dict(model=args.model, frame=[w, h], tokens=args.tokens, machine=machine(), torch=torch.__version__,
                  threads=torch.get_num_threads(), load_average=os.getloadavg(), variants={},
                  command="python benchmarks/bench_int8.py " + " ".join(argv if argv is not None else sys.argv[1:]))
    for q, eng in engines.items():
        got = [answer(eng, img, p, n, ref.tokens) for (img, p, n), ref in zip(cases + [(frame, PROMPT, 0)], refs)]
        agree = [float(np.mean([a == b for a, b in zip(g.tokens, r.tokens)])) for g, r in zip(got, refs)]
        dl = [max(float((a - b).abs().max()) for a, b in zip(g.logits, r.logits)) for g, r in zip(got, refs)]
        report["variants"][q] = dict(fixtures=dict(token_agreement=float(np.mean(agree[:-1])),
                                                   max_dlogits=max(dl[:-1])),
                                     frame=dict(token_agreement=agree[-1], max_dlogits=dl[-1]))
    lat, _ = timed({q: (lambda e=e: answer(e, frame, PROMPT, args.tokens)) for q, e in engines.items()}, args.reps)
    for q, v in lat.items():
        st = v["stages_ms"]
        report["variants"][q]["latency"] = dict(total_ms=v["total_ms"], stages_ms=st,
                                                x_fp32=v["total_ms"] / lat["none"]["total_ms"],
                                                decode_x_fp32=st["decode"] / lat["none"]["stages_ms"]["decode"])
    report["load_average_after"] = os.getloadavg()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"int8_{args.tag}.json").write_text(json.dumps(report, indent=2) + "\n")
    lines = [f"{report['machine']['cpu']}, {report['threads']} threads, load {report['load_average'][0]:.1f} -> "
             f"{report['load_average_after'][0]:.1f}",
             "| --quant | total ms | x fp32 | " + " | ".join(STAGES) + " | decode x fp32 | fixtures agreement / "
             "max dlogits | frame agreement / max dlogits |"]
    for q, v in report["variants"].items():
        lt, f, fr = v["latency"], v["fixtures"], v["frame"]
        lines.append(f"| {q} | {lt['total_ms']:.0f} | {lt['x_fp32']:.2f} | "
                     + " | ".join(f"{lt['stages_ms'][s]:.0f}" for s in STAGES)
                     + f" | {lt['decode_x_fp32']:.2f} | {f['token_agreement']:.2f} / {f['max_dlogits']:.2e} | "
                     f"{fr['token_agreement']:.2f} / {fr['max_dlogits']:.2e} |")
    print("\n".join(lines))
    return 0


def best(r: dict, min_agreement: float = 0.95) -> str | None:
    """The fastest int8 variant whose fixture token agreement is >= min_agreement."""
    ok = [(v["latency"]["total_ms"], n) for n, v in r["variants"].items()
          if v["config"].get("quant") == "int8" and v["fixtures"]["token_agreement"] >= min_agreement]
    return min(ok)[1] if ok else None


def markdown(r: dict) -> str:
    from bench_onnx import STAGES

    m = r["machine"]
    lines = [f"# int8 exports on ORT CPU: {r['model']} at {r['frame'][0]}x{r['frame'][1]} ({r['image_tokens']} image "
             f"tokens, {r['tokens']} new tokens, loop mode)", "",
             f"Machine: {m['cpu']} ({m['cpu_count']} CPUs, flags: {', '.join(m['flags']) or 'none of interest'}), "
             f"{r['threads']} threads, onnxruntime {r['onnxruntime']}, load average {r['load_average'][0]:.1f} before "
             f"/ {r['load_average_after'][0]:.1f} after. Command: `{r['command']}`", "",
             "| variant | total ms | x fp32 | " + " | ".join(STAGES) + " | decode x fp32 |",
             "|---|---:|---:|" + "---:|" * len(STAGES) + "---:|"]
    for n, v in r["variants"].items():
        lat = v["latency"]
        lines.append(f"| {n} | {lat['total_ms']:.1f} | {v.get('x_fp32', float('nan')):.2f} | "
                     + " | ".join(f"{lat['stages_ms'][s]:.1f}" for s in STAGES)
                     + f" | {v.get('decode_x_fp32', float('nan')):.2f} |")
    lines += ["", "| variant | LLM MiB | LLM x fp16 | vision MiB | fixtures: token agreement | fixtures: max abs "
                  "dlogits | fixtures: image rel | frame: max abs dlogits | frame: agreement (forced / free) |",
              "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for n, v in r["variants"].items():
        b, f, d = v["bytes"], v["fixtures"], v["frame_drift"]
        lines.append(f"| {n} | {b['llm'] / 2**20:.1f} | {b['llm_ratio_vs_fp16']:.3f} | {b['vision'] / 2**20:.1f} | "
                     f"{f['token_agreement']:.2f} | {f['max_dlogits']:.2e} | "
                     f"{max(f['image_embeds_rel'], f['reencoded_rel']):.1e} | {d['max_dlogits']:.2e} | "
                     f"{d['token_agreement']:.2f} / {v['frame_free_running_agreement']:.2f} |")
    lines += ["", f"Fastest int8 variant with fixture token agreement >= 0.95: **{r['best_int8']}**."]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
