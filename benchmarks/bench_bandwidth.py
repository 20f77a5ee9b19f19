"""Memory bandwidth (a STREAM-like triad) and decode ms/token against the bandwidth floor (bytes read per token /
bandwidth) for the torch and ORT backends.

    python benchmarks/bench_bandwidth.py [--model small-qwen2.5-vl] [--size 640x360] [--steps 16] [--reps 3]
                                         [--mib 256] [--backends torch,torch-dynamic,onnx]
                                         [--onnx-artifact DIR] [--threads N] [--kv-lengths 744,3000]
                                         [--tag cpu]
    python benchmarks/bench_bandwidth.py --stream-only           # the triad alone, no model

Triad: a = b + s*c over three float64 arrays of --mib MiB each, numpy on 1 thread and on N threads (--threads, or
all cores; each thread a contiguous slice, processed in L2-sized blocks so the temporary s*c never leaves cache: 3
streams, as in STREAM), and torch (one fused kernel) on 1 and N threads. Bandwidth counts 24 bytes per element (no
write-allocate), best of --reps, as STREAM reports. A read-only sum over the same arrays is reported too, since
decoding mostly reads.

Decode: the fast loop on one frame, then --steps teacher-forced decode steps (fixed tokens, so EOS cannot cut it
short); ms/token = the driver's "decode" stage / steps (the per-step host argmax is outside it and tiny). Bytes per
token = the LLM weights every step reads (all decoder weights and lm_head; one embedding row) + the KV cache it
attends over (its mean length over the steps). floor = bytes / the faster triad at the decode's thread count.
Each backend is timed interleaved (torch, onnx, torch, onnx, ...). --kv-lengths also times the ORT decoder step
alone on caches of those lengths (the KV share of a token grows with the context). Writes bandwidth_<tag>.json
into --out.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("HF_HUB_OFFLINE", "1")

PROMPT = "Is it safe for the robot to pass between the two people on the left?"
BACKENDS = ("torch", "torch-dynamic", "onnx")  # torch-dynamic: the torch backend on DynamicCache (before/after)
BLOCK = 1 << 15  # float64 elements per block (256 KiB): the temporary stays in L2


def _triad_slice(a, b, c, s, lo, hi, tmp):
    for i in range(lo, hi, BLOCK):
        j = min(i + BLOCK, hi)
        t = tmp[: j - i]
        np.multiply(c[i:j], s, out=t)
        np.add(b[i:j], t, out=a[i:j])


def _sum_slice(a, lo, hi, out, k):
    out[k] = float(a[lo:hi].sum())


def _parallel(fn, n, threads, *args):
    """fn over `threads` contiguous slices of [0, n), each on its own thread (numpy releases the GIL)."""
    bounds = np.linspace(0, n, threads + 1).astype(int)
    sums = np.empty(threads)
    extra = (lambda k: (sums, k)) if fn is _sum_slice else (lambda k: (np.empty(BLOCK),))
    if threads == 1:
        fn(*args, 0, n, *extra(0))
        return
    ts = [threading.Thread(target=fn, args=(*args, bounds[k], bounds[k + 1], *extra(k))) for k in range(threads)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()


def stream(mib: int = 256, reps: int = 5, threads: int | None = None) -> dict:
    """GB/s of the triad and of a read-only sum: numpy 1 thread, numpy `threads` threads, torch (if importable)."""
    threads = threads or os.cpu_count() or 1
    n = mib * 2**20 // 8
    a, b, c = np.zeros(n), np.full(n, 1.0), np.full(n, 2.0)
    s = 3.0
    out = dict(array_mib=mib, elements=n, threads=threads, reps=reps)

    def best(fn):
        fn()  # first touch / warm-up
        ts = []
        for _ in range(reps):
            t = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t)
        return min(ts), statistics.median(ts)

    for k in sorted({1, threads}):
        tb, tm = best(lambda k=k: _parallel(_triad_slice, n, k, a, b, c, s))
        out[f"numpy_triad_{k}t_gbs"] = 24 * n / tb / 1e9
        out[f"numpy_triad_{k}t_median_gbs"] = 24 * n / tm / 1e9
        tb, _ = best(lambda k=k: _parallel(_sum_slice, n, k, a))
        out[f"numpy_read_{k}t_gbs"] = 8 * n / tb / 1e9
    if not np.allclose(a[:: max(n // 97, 1)], b[0] + s * c[0]):
        raise RuntimeError("triad result is wrong")
    try:
        import torch
    except ImportError:
        return out
    ta, tb_, tc = (torch.from_numpy(x) for x in (a, b, c))
    was = torch.get_num_threads()
    for k in sorted({1, threads}):
        torch.set_num_threads(k)
        t_best, _ = best(lambda: torch.add(tb_, tc, alpha=s, out=ta))
        out[f"torch_triad_{k}t_gbs"] = 24 * n / t_best / 1e9
        t_best, _ = best(lambda: ta.sum())
        out[f"torch_read_{k}t_gbs"] = 8 * n / t_best / 1e9
        # the floor's bandwidth at k threads: the faster triad (torch's is one fused pass, numpy's is blocked)
        out[f"triad_{k}t_gbs"] = max(out[f"numpy_triad_{k}t_gbs"], out[f"torch_triad_{k}t_gbs"])
    torch.set_num_threads(was)
    return out


def _llm_weight_bytes_torch(bb) -> int:
    """Bytes a decode step reads: every LLM parameter except the input embedding table (one row of it), plus
    lm_head (counted once even when tied)."""
    lm = bb.model.model.language_model
    emb = bb.model.get_input_embeddings().weight
    seen, n = set(), 0
    for p in list(lm.parameters()) + list(bb.model.lm_head.parameters()):
        if id(p) in seen or (p is emb and p is not bb.model.lm_head.weight):
            continue
        seen.add(id(p))
        n += p.numel() * p.element_size()
    return n


def _kv_bytes(n_layers, kv_heads, head_dim, length, itemsize=4) -> int:
    return 2 * n_layers * kv_heads * head_dim * length * itemsize


def decode_bench(args, bw: dict) -> dict:
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)

    from edgevr.backbones import load_backbone
    from edgevr.export import ExportConfig, export_artifact, fixture_image
    from edgevr.reasoner import resolve_reasoner
    from edgevr.engine import EngineSpec, open_engine

    w, h = (int(x) for x in args.size.split("x"))
    bb = load_backbone(args.model)
    reasoner = resolve_reasoner("random:0", bb)
    frame = fixture_image((w, h), seed=11)
    eng = open_engine(EngineSpec(reasoner=None), bb=bb, reasoner=reasoner)
    first = eng.answer(frame, PROMPT, mode="loop", max_new_tokens=4)
    forced = (first.tokens * (args.steps + 1))[: args.steps + 1]  # steps+1 argmaxes = steps decode calls
    tc = bb.text_config
    kv_heads, head_dim = tc.num_key_value_heads, getattr(tc, "head_dim", None) or tc.hidden_size // tc.num_attention_heads
    # sequence length: pass 1 + pass 2 suffix, then one more key per step
    from edgevr.driver import layout

    im = [bb.preprocess(frame)]
    L0 = layout(eng.backend, [im], [eng.plan(im, PROMPT)], pass2=True)[1].ids.shape[1]
    runners, info = {}, {}
    engines = {"torch": eng}
    if "torch-dynamic" in args.backends:  # before/after: transformers' DynamicCache (a torch.cat per token)
        from transformers import DynamicCache

        engines["torch-dynamic"] = open_engine(EngineSpec(reasoner=None), bb=bb, reasoner=reasoner)
        engines["torch-dynamic"].backend.new_cache = DynamicCache
    for name, e in engines.items():
        if name in args.backends:
            def torch_run(e=e):
                return e.answer(frame, PROMPT, mode="loop", force_tokens=forced)

            runners[name] = torch_run
            info[name] = dict(weight_bytes=_llm_weight_bytes_torch(bb), threads=torch.get_num_threads())
    tmp = None
    if "onnx" in args.backends:
        from edgevr.export.quantize import weight_bytes

        art = args.onnx_artifact
        if art is None:
            tmp = tempfile.TemporaryDirectory()
            art = Path(tmp.name) / "fp32"
            export_artifact(ExportConfig(model=args.model, out=str(art)), bb=bb, reasoner=reasoner, progress=False)
        dep = open_engine(EngineSpec(backend="onnx", artifact=str(art), device="cpu", threads=args.threads))
        wb = weight_bytes(Path(art) / "decoder.onnx")["total"]
        runners["onnx"] = lambda: dep.answer(frame, PROMPT, mode="loop", force_tokens=forced)
        info["onnx"] = dict(weight_bytes=wb, threads=args.threads or "ORT default",
                            artifact=str(args.onnx_artifact or "fp32 export of --model"))
    runs = {k: [] for k in runners}
    for fn in runners.values():
        fn()
    for _ in range(args.reps):
        for k, fn in runners.items():
            runs[k].append(fn().timings_ms["decode"] / args.steps)
    mean_len = L0 + (args.steps + 1) / 2
    kv = _kv_bytes(tc.num_hidden_layers, kv_heads, head_dim, mean_len)
    key = f"triad_{bw['threads']}t_gbs"  # the triad at the decode's thread count
    gbs = bw[key]
    out = dict(prefix_tokens=L0, steps=args.steps, mean_kv_len=mean_len, kv_bytes_per_token=kv, floor_bandwidth=key,
               floor_gbs=gbs)
    for k, ms in runs.items():
        bytes_tok = info[k]["weight_bytes"] + kv
        floor_ms = bytes_tok / (gbs * 1e9) * 1e3
        med = statistics.median(ms)
        out[k] = dict(**info[k], bytes_per_token=bytes_tok, ms_per_token=med, ms_per_token_runs=ms,
                      floor_ms=floor_ms, x_floor=med / floor_ms,
                      effective_gbs=bytes_tok / (med / 1e3) / 1e9)
    if "onnx" in runners and args.kv_lengths:
        out["onnx_kv_sweep"] = kv_sweep(dep.backend, args.kv_lengths, info["onnx"]["weight_bytes"], gbs, args.reps)
    if tmp is not None:
        tmp.cleanup()
    return out


def kv_sweep(be, lengths: list[int], weight_bytes: int, gbs: float, reps: int) -> list[dict]:
    """The ORT decoder's step alone on a cache of L columns (random keys/values, one text token, batch 1), for each L:
    ms per step, median of `reps` rounds of 10 steps, against (weights + KV bytes) / bandwidth."""
    from edgevr import index

    bb, rng, rows = be.bb, np.random.default_rng(0), []
    for L in lengths:
        cache = {k: rng.standard_normal(a.shape[:2] + (L,) + a.shape[3:], dtype=np.float32)
                 for k, a in be.new_cache().items()}
        x = be.embed([bb["eos_ids"][0]], None)
        pos = np.full((3, 1, 1) if bb["mrope"] else (1, 1), L, dtype=np.int64)
        masks = index.decode_masks(np.ones((1, L + 1), dtype=np.int64), bb["sliding_window"])
        be._run(x, pos, cache, masks)  # warm-up
        times = []
        for _ in range(reps):
            t = time.perf_counter()
            for _ in range(10):
                be._run(x, pos, cache, masks)  # the same cache each time: every step reads L columns
            times.append((time.perf_counter() - t) / 10 * 1e3)
        kv = _kv_bytes(bb["n_layers"], bb["n_kv_heads"], bb["head_dim"], L)
        floor = (weight_bytes + kv) / (gbs * 1e9) * 1e3
        ms = statistics.median(times)
        rows.append(dict(kv_len=L, kv_bytes=kv, ms_per_step=ms, ms_runs=times, floor_ms=floor, x_floor=ms / floor))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="small-qwen2.5-vl")
    ap.add_argument("--size", default="640x360")
    ap.add_argument("--steps", type=int, default=16)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--mib", type=int, default=256, help="MiB per triad array (3 arrays)")
    ap.add_argument("--backends", default="torch,onnx")
    ap.add_argument("--threads", type=int, default=0, help="torch and ORT intra-op threads (0: library default)")
    ap.add_argument("--onnx-artifact", default=None, help="an artifact to time (default: a fresh fp32 export)")
    ap.add_argument("--kv-lengths", default="", help="also time the ORT decoder step alone at these KV lengths "
                    "(comma-separated), e.g. 744,1500,3000,6000")
    ap.add_argument("--stream-only", action="store_true")
    ap.add_argument("--tag", default="cpu")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results"))
    args = ap.parse_args(argv)
    args.backends = args.backends.split(",")
    try:
        args.kv_lengths = [int(x) for x in args.kv_lengths.split(",") if x]
    except ValueError:
        ap.error(f"--kv-lengths {args.kv_lengths!r}: expected comma-separated integers")
    if any(x < 1 for x in args.kv_lengths):
        ap.error("--kv-lengths must be positive")
    bad = [b for b in args.backends if b not in BACKENDS]
    if bad:
        ap.error(f"unknown backend {', '.join(bad)}; use {', '.join(BACKENDS)}")
    from edgevr.hw import cpu_info

    info = cpu_info()
    report = dict(machine=dict(cpu=info["model"], flags=info["flags"], cpu_count=os.cpu_count()),
                  load_average=os.getloadavg(),
                  command="python benchmarks/bench_bandwidth.py " + " ".join(argv if argv is not None else sys.argv[1:]))
    report["stream"] = bw = stream(args.mib, reps=args.reps + 2, threads=args.threads or None)
    if not args.stream_only:
        report["model"], report["frame"] = args.model, args.size
        report["decode"] = decode_bench(args, bw)
    report["load_average_after"] = os.getloadavg()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"bandwidth_{args.tag}.json").write_text(json.dumps(report, indent=2) + "\n")
    print(summary(report))
    return 0


def summary(r: dict) -> str:
    s = r["stream"]
    lines = [f"{r['machine']['cpu']} ({r['machine']['cpu_count']} CPUs), load {r['load_average'][0]:.1f} -> "
             f"{r['load_average_after'][0]:.1f}",
             "triad GB/s: " + ", ".join(f"{k[:-4]} {v:.1f}" for k, v in s.items() if k.endswith("_gbs"))]
    d = r.get("decode")
    if d:
        for k in BACKENDS:
            if k in d:
                v = d[k]
                lines.append(f"{k}: {v['ms_per_token']:.2f} ms/token, floor {v['floor_ms']:.2f} ms "
                             f"({v['bytes_per_token'] / 2**20:.1f} MiB/token), {v['x_floor']:.2f}x the floor, "
                             f"{v['effective_gbs']:.1f} GB/s effective")
        lines.append(f"floor bandwidth: {d['floor_bandwidth'][:-4]} = {d['floor_gbs']:.1f} GB/s")
        for row in d.get("onnx_kv_sweep", []):
            lines.append(f"onnx decoder step at KV {row['kv_len']}: {row['ms_per_step']:.2f} ms, floor "
                         f"{row['floor_ms']:.2f} ms, {row['x_floor']:.2f}x")
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
