"""Latency, FLOPs and peak memory against the number of images per prompt (K), baseline and loop.

    python benchmarks/bench_images.py [--model small-qwen2.5-vl] [--size 640x360] [--images 1,2,4] [--reps 3]
                                      [--label quiet] [--tag small_cpu] [--out benchmarks/results]

Each K is one `edgevr bench --images K --modes baseline,loop` run (interleaved rounds, a fresh process per mode
for peak RSS, executed FLOPs). Writes bench_images_<tag>.json (with every K's full bench report) and
bench_images_<tag>.md. Memory should grow linearly in K beyond attention: the working memory (peak RSS minus
the RSS after loading) is fitted by a line through K's values, the growth from K=2 to K=4 is compared with twice
the growth from 1 to 2, and beside it stands the one quadratic term, the largest LLM attention-score matrix
(heads x queries x keys x 4 bytes, if materialised), from the plan's token counts.
--reanalyse rebuilds the tables from a saved bench_images_<tag>.json without running anything.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

MODES = ("baseline", "loop")


def attention(model: str, size, k: int) -> dict:
    """Token counts of the benchmark's prompt with k frames, and the largest attention-score matrix of the LLM
    for the baseline (pass 1) and the loop (pass 1, or pass 2's suffix against the whole sequence)."""
    from edgevr.backbones import load_backbone
    from edgevr.bench import PROMPT
    from edgevr.benchlib.common import samples
    from edgevr.sequence import build_plan

    bb = load_backbone(model)
    imgs = [bb.preprocess(f) for f in (samples(1, k, size)[0] if k > 1 else samples(1, 1, size))]
    plan = build_plan(bb, PROMPT, imgs)
    l1, l2, heads = len(plan.pass1_ids), len(plan.pass2_ids), int(bb.text_config.num_attention_heads)
    mb = 4 * heads / 2 ** 20
    return dict(pass1_tokens=l1, pass2_tokens=l2, baseline_scores_mb=mb * l1 * l1,
                loop_scores_mb=mb * max(l1 * l1, (l2 - l1) * l2))


def row(k: int, report: dict, att: dict) -> dict:
    out = dict(images=k, attention=att)
    for m in MODES:
        r = report["modes"][m]
        work = r["peak_mem_mb"] - r["loaded_rss_mb"] if r.get("peak_mem_mb") and r.get("loaded_rss_mb") else None
        out[m] = dict(latency_ms_p50=r["latency_ms_p50"], latency_ms_ci=r["latency_ms_ci"],
                      tflops_per_sample=r.get("tflops_per_sample"), peak_rss_mb=r.get("peak_mem_mb"),
                      loaded_rss_mb=r.get("loaded_rss_mb"), working_mb=work)
    ratio = report["ratios"].get("loop/baseline", {})
    out["loop_vs_baseline"] = dict(latency=ratio.get("median"), latency_ci=ratio.get("ci"),
                                   flops=report["modes"]["loop"].get("flops_vs_baseline"))
    return out


def linearity(rows: list[dict], mode: str) -> dict:
    """The working memory per K: a least-squares line, its worst residual, and the 2->4 vs 1->2 growth."""
    ks = [r["images"] for r in rows]
    ys = [r[mode]["working_mb"] for r in rows]
    if any(y is None for y in ys) or len(ks) < 2:
        return dict(mode=mode, error="no peak memory measured")
    n, mk, my = len(ks), sum(ks) / len(ks), sum(ys) / len(ys)
    slope = sum((k - mk) * (y - my) for k, y in zip(ks, ys)) / sum((k - mk) ** 2 for k in ks)
    resid = max(abs(y - (my + slope * (k - mk))) for k, y in zip(ks, ys))
    by_k = dict(zip(ks, ys))
    scores = {r["images"]: r["attention"][f"{mode}_scores_mb"] for r in rows}
    out = dict(mode=mode, mb_per_image=slope, max_residual_mb=resid)
    if {1, 2, 4} <= set(by_k) and by_k[2] != by_k[1]:
        out["growth_2_to_4_over_2x_growth_1_to_2"] = (by_k[4] - by_k[2]) / (2 * (by_k[2] - by_k[1]))
        out["excess_over_linear_2_to_4_mb"] = (by_k[4] - by_k[2]) - 2 * (by_k[2] - by_k[1])
        out["attention_scores_excess_2_to_4_mb"] = (scores[4] - scores[2]) - 2 * (scores[2] - scores[1])
    return out


def markdown(doc: dict) -> str:
    lines = [f"# Images per prompt: {doc['model']} at {doc['size']} ({doc['label']})", "",
             f"Machine: {doc['machine'].get('processor', '?')}, {doc['machine'].get('cpus', '?')} CPUs; "
             f"{doc['reps']} interleaved rounds per K after 1 warm-up; command: `{doc['command']}`", "",
             "| K | baseline ms | loop ms | loop/baseline | baseline TFLOPs | loop TFLOPs | loop/baseline FLOPs "
             "| baseline peak RSS MB | loop peak RSS MB | loop working MB | pass-2 tokens | loop attention scores MB |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]

    def f(v, p=1):
        return "n/a" if v is None else f"{v:.{p}f}"

    for r in doc["rows"]:
        b, lp, x = r["baseline"], r["loop"], r["loop_vs_baseline"]
        lines.append(f"| {r['images']} | {f(b['latency_ms_p50'])} | {f(lp['latency_ms_p50'])} | {f(x['latency'], 2)} "
                     f"| {f(b['tflops_per_sample'], 4)} | {f(lp['tflops_per_sample'], 4)} | {f(x['flops'], 2)} "
                     f"| {f(b['peak_rss_mb'])} | {f(lp['peak_rss_mb'])} | {f(lp['working_mb'])} "
                     f"| {r['attention']['pass2_tokens']} | {f(r['attention']['loop_scores_mb'])} |")
    lines.append("")
    for lin in doc["memory_linearity"]:
        if "error" in lin:
            lines.append(f"- {lin['mode']}: {lin['error']}")
            continue
        g = lin.get("growth_2_to_4_over_2x_growth_1_to_2")
        lines.append(f"- {lin['mode']} working memory (peak RSS - loaded RSS): {lin['mb_per_image']:.1f} MB per "
                     f"image, largest residual from a line {lin['max_residual_mb']:.1f} MB"
                     + (f", growth 2->4 / (2 x growth 1->2) = {g:.2f} (1 = linear): "
                        f"{lin['excess_over_linear_2_to_4_mb']:.1f} MB above a line, where the LLM's attention "
                        f"scores, if materialised, would add {lin['attention_scores_excess_2_to_4_mb']:.1f} MB"
                        if g is not None else ""))
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    from edgevr.bench import BenchConfig, machine_info
    from edgevr.benchlib.run import run_bench
    from edgevr.cliargs import parse_size

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="small-qwen2.5-vl")
    ap.add_argument("--size", default="640x360")
    ap.add_argument("--images", default="1,2,4")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--max-new-tokens", type=int, default=8)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--label", default="quiet box", help="how loaded the machine was, written into the results")
    ap.add_argument("--tag", default="small_cpu", help="file name suffix: bench_images_<tag>.json")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results"))
    ap.add_argument("--reanalyse", action="store_true", help="rebuild the tables from the saved JSON")
    args = ap.parse_args(argv)
    out = Path(args.out)
    if args.reanalyse:
        doc = json.loads((out / f"bench_images_{args.tag}.json").read_text())
        size = parse_size(doc["size"])
        doc["rows"] = [row(int(k), r, attention(doc["model"], size, int(k))) for k, r in doc["reports"].items()]
        return write(out, args.tag, doc)
    ks = [int(k) for k in args.images.split(",")]
    command = "python benchmarks/bench_images.py " + " ".join(argv if argv is not None else sys.argv[1:])
    reports, rows = {}, []
    for k in ks:
        cfg = BenchConfig(model=args.model, modes=list(MODES), image_size=parse_size(args.size), images=k,
                          reps=args.reps, min_rounds=1, max_rounds=max(1, args.reps), max_seconds=3600.0,
                          max_new_tokens=args.max_new_tokens, threads=args.threads, hf_generate=False)
        print(f"bench_images: K={k}", file=sys.stderr)
        reports[k] = run_bench(cfg, f"edgevr bench --images {k} --modes baseline,loop --reps {args.reps}",
                               progress=False)
        rows.append(row(k, reports[k], attention(args.model, parse_size(args.size), k)))
    doc = dict(kind="images_per_prompt", model=args.model, size=args.size, reps=args.reps, label=args.label,
               command=command, machine=machine_info("cpu"), rows=rows, reports={str(k): r for k, r in reports.items()})
    return write(out, args.tag, doc)


def write(out: Path, tag: str, doc: dict) -> int:
    doc["memory_linearity"] = [linearity(doc["rows"], m) for m in MODES]
    out.mkdir(parents=True, exist_ok=True)
    (out / f"bench_images_{tag}.json").write_text(json.dumps(doc, indent=2) + "\n")
    md = markdown(doc)
    (out / f"bench_images_{tag}.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
