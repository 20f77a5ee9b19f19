"""The adaptive loop's cost/agreement curve over tau on the synthetic social-scene test split.

For each tau: the fraction of samples answered from pass 1 (pass 2 skipped), the mean latency and FLOPs per
sample, and the agreement of the answers with the full loop's (tau=1) and with the plain model's (tau=0).

    python benchmarks/bench_adaptive.py --model tiny-qwen2.5-vl --reasoner runs/r1/reasoner --n 40 \
        --json benchmarks/results/adaptive.json --plot benchmarks/results/adaptive.png
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

from tqdm import tqdm

from edgevr.bench import count_flops, machine_info
from edgevr.benchlib import noise
from edgevr.benchlib.env import fingerprint, software
from edgevr.engine import EngineSpec, open_engine
from edgevr.synth import format_mcq, generate


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="tiny-qwen2.5-vl")
    ap.add_argument("--reasoner", default="random:0")
    ap.add_argument("--n", type=int, default=30)
    ap.add_argument("--seed", type=int, default=1234)
    ap.add_argument("--image-size", default="320x180")
    ap.add_argument("--taus", default="auto",
                    help="comma-separated, or auto: 0, 1 and the deciles of the observed first-token probability")
    ap.add_argument("--max-new-tokens", type=int, default=6)
    ap.add_argument("--json", default=None)
    ap.add_argument("--plot", default=None)
    args = ap.parse_args(argv)
    w, h = (int(x) for x in args.image_size.split("x"))
    samples = generate(args.n, seed=args.seed, size=(w, h))
    before = noise.sample(1.0)
    window = noise.CpuWindow().start()
    eng = open_engine(EngineSpec(model=args.model, reasoner=args.reasoner))
    prompts = [format_mcq(s.question, s.options) for s in samples]

    def answers(mode, tau=0.5):
        out, lat = [], []
        for s, p in zip(samples, prompts):
            t = time.perf_counter()
            out.append(eng.answer(s.image, p, mode=mode, tau=tau, max_new_tokens=args.max_new_tokens))
            lat.append((time.perf_counter() - t) * 1e3)
        return out, lat

    loop, _ = answers("loop")
    base, _ = answers("baseline")
    if args.taus == "auto":
        probs = sorted(r.first_token_prob for r in base)
        taus = sorted({0.0, 1.0, *(probs[int(q * (len(probs) - 1))] - 1e-9 for q in (0.1, 0.3, 0.5, 0.7, 0.9))})
    else:
        taus = [float(t) for t in args.taus.split(",")]
    rows = []
    for tau in tqdm(taus, desc="tau", file=sys.stderr):
        res, lat = answers("adaptive", tau)
        flops = statistics.mean(count_flops(eng, [s.image], [p], "adaptive", tau, args.max_new_tokens)
                                for s, p in zip(samples[:5], prompts[:5]))
        rows.append(dict(tau=tau, skipped_fraction=statistics.mean(r.skipped_pass2 for r in res),
                         latency_ms_mean=statistics.mean(lat), tflops_per_sample_first5=flops / 1e12,
                         agree_with_loop=statistics.mean(a.tokens == b.tokens for a, b in zip(res, loop)),
                         agree_with_baseline=statistics.mean(a.tokens == b.tokens for a, b in zip(res, base))))
    print("| tau | skipped | latency ms | TFLOPs/sample | = loop | = baseline |\n|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['tau']:.4g} | {r['skipped_fraction']:.2f} | {r['latency_ms_mean']:.1f} | "
              f"{r['tflops_per_sample_first5']:.5f} | {r['agree_with_loop']:.2f} | {r['agree_with_baseline']:.2f} |")
    during = window.stop()
    verdict = noise.assess(before, during, noise.sample(1.0), {})
    if verdict["warning"]:  # latencies here are single passes over the split, not interleaved: say so
        print(verdict["warning"], file=sys.stderr)
    report = dict(model=args.model, reasoner=args.reasoner, n=args.n, command="python " + " ".join(sys.argv),
                  machine=machine_info("cpu"), fingerprint=fingerprint("cpu"), software=software(),
                  noise=dict(verdict, before=before, during=during), rows=rows)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2)
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(5, 3.2))
        ax.plot([r["skipped_fraction"] for r in rows], [r["agree_with_loop"] for r in rows], "o-")
        for r in rows:
            ax.annotate(f"τ={r['tau']:g}", (r["skipped_fraction"], r["agree_with_loop"]), fontsize=7)
        ax.set_xlabel("fraction answered from pass 1")
        ax.set_ylabel("agreement with the full loop")
        fig.tight_layout()
        fig.savefig(args.plot, dpi=120)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
