"""Decode ms/token on the old graph (decoder.onnx: the KV concatenated every step) vs the step graph
(decoder_step.onnx: T=1, GroupQueryAttention writing the KV in place), at several KV lengths, against the
memory-bandwidth floor (weights + KV bytes / benchmarks/bench_bandwidth.py's triad at the same thread count).

    python benchmarks/bench_decode_step.py [--model small-qwen2.5-vl] [--artifact DIR] [--threads 1]
                                           [--kv-lengths 100,744,3000,6000] [--reps 5] [--tag cpu]

Per KV length L: one engine step (OnnxBackend.step: embedding, masks, the graph) on a random cache of L columns,
repeated on the same L (the old path is handed the same dict each time; the step graph's KvBuffers is reset to L
columns), median over --reps rounds of 10 steps, old and step interleaved. Also: the driver's decode stage on one
frame (the fast loop, --steps teacher-forced tokens), the step session's extra RSS, and the node counts of both
graphs after ORT's optimisations. Writes decode_step_<tag>.json into --out.
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE.parent), str(HERE)]
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from bench_bandwidth import PROMPT, _kv_bytes, stream  # noqa: E402


def rss_mib() -> float:
    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)  # freed memory back to the OS, so RSS counts what is held
    except OSError:
        pass
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS")) / 1024


def _seq(be, L: int):
    from edgevr.driver import Seq

    ids = np.full((1, L + 1), be.bb["eos_ids"][0], dtype=np.int64)
    pos = np.arange(L + 1)[None]
    if be.bb["mrope"]:
        pos = np.broadcast_to(pos, (3, 1, L + 1)).copy()
    return Seq(ids, np.ones_like(ids), pos, L)


def sweep(be, step_graph, lengths, weight_bytes: int, gbs: float, reps: int) -> list[dict]:
    from edgevr.deploy.step import KvBuffers

    rng, rows, token = np.random.default_rng(0), [], [be.bb["eos_ids"][0]]
    for L in lengths:
        cache = {k: rng.standard_normal(a.shape[:2] + (L,) + a.shape[3:], dtype=np.float32)
                 for k, a in be.new_cache().items()}
        kv, seq = KvBuffers.of(cache, L + 1), _seq(be, L)

        def old():
            be.step_graph = None
            be.step(seq, token, cache)

        def new():
            be.step_graph = step_graph
            kv.n = L  # the same L columns every time: column L is rewritten
            be.step(seq, token, kv)

        times = {"old": [], "step": []}
        for _ in range(reps + 1):
            for name, fn in (("old", old), ("step", new)):
                t = time.perf_counter()
                for _ in range(10):
                    fn()
                times[name].append((time.perf_counter() - t) / 10 * 1e3)
        kvb = _kv_bytes(be.bb["n_layers"], be.bb["n_kv_heads"], be.bb["head_dim"], L)
        floor = (weight_bytes + kvb) / (gbs * 1e9) * 1e3
        row = dict(kv_len=L, kv_bytes=kvb, floor_ms=floor)
        for name, ts in times.items():
            ms = statistics.median(ts[1:])  # the first round warms up
            row[name] = dict(ms_per_token=ms, ms_runs=ts[1:], x_floor=ms / floor)
        row["speedup"] = row["old"]["ms_per_token"] / row["step"]["ms_per_token"]
        rows.append(row)
        be.step_graph = step_graph
    return rows


def end_to_end(eng, frame, steps: int, reps: int) -> dict:
    """The driver's decode stage per token on one frame (fast loop), step graph on vs off, interleaved."""
    be, sg = eng.backend, eng.backend.step_graph
    first = eng.answer(frame, PROMPT, mode="loop", max_new_tokens=4)
    forced = (first.tokens * (steps + 1))[: steps + 1]
    out, tokens = {"old": [], "step": []}, {}
    for _ in range(reps + 1):
        for name, graph in (("old", None), ("step", sg)):
            be.step_graph = graph
            r = eng.answer(frame, PROMPT, mode="loop", force_tokens=forced)
            out[name].append(r.timings_ms["decode"] / steps)
            tokens[name] = r.tokens
    be.step_graph = sg
    return dict(steps=steps, same_tokens=tokens["old"] == tokens["step"],
                **{k: dict(ms_per_token=statistics.median(v[1:]), ms_runs=v[1:]) for k, v in out.items()})


def optimized_nodes(path: Path, threads: int) -> dict:
    import onnx
    import onnxruntime as ort

    with tempfile.TemporaryDirectory() as d:
        opts = ort.SessionOptions()
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.intra_op_num_threads = threads or 1
        opts.optimized_model_filepath = str(Path(d) / "opt.onnx")
        ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        g = onnx.load(opts.optimized_model_filepath, load_external_data=False).graph
    ops: dict = {}
    for n in g.node:
        ops[n.op_type] = ops.get(n.op_type, 0) + 1
    return dict(nodes=len(g.node), ops=dict(sorted(ops.items(), key=lambda kv: -kv[1])))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="small-qwen2.5-vl")
    ap.add_argument("--artifact", default=None, help="an artifact with decoder_step.onnx (default: fp32 export)")
    ap.add_argument("--kv-lengths", default="100,744,3000,6000")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--steps", type=int, default=16)
    ap.add_argument("--mib", type=int, default=256, help="MiB per triad array")
    ap.add_argument("--note", default=None, help="what else the machine was doing (default: said for *shared* tags)")
    ap.add_argument("--tag", default="cpu")
    ap.add_argument("--out", default=str(HERE / "results"))
    args = ap.parse_args(argv)
    lengths = [int(x) for x in args.kv_lengths.split(",") if x]
    if args.note is None and "shared" in args.tag:
        args.note = "the machine's other core was busy with a training job the whole time"

    import torch

    torch.set_num_threads(max(args.threads, 1))
    from edgevr.benchlib.env import cpu_features, fingerprint, software
    from edgevr.deploy import DeployEngine
    from edgevr.deploy.step import open_step
    from edgevr.export import ExportConfig, export_artifact, fixture_image
    from edgevr.export.quantize import weight_bytes

    report = dict(command="python benchmarks/bench_decode_step.py " + " ".join(argv if argv is not None else
                                                                                sys.argv[1:]),
                  note=args.note, machine=dict(**fingerprint(), cpu_features=cpu_features()), software=None,
                  load_average=os.getloadavg(), model=args.model, threads=args.threads)
    report["stream"] = bw = stream(args.mib, reps=5, threads=args.threads or None)
    gbs = bw[f"triad_{bw['threads']}t_gbs"]
    tmp = None
    art = args.artifact
    if art is None:
        tmp = tempfile.TemporaryDirectory()
        art = Path(tmp.name) / "fp32"
        export_artifact(ExportConfig(model=args.model, out=str(art), fixture_tokens=4), progress=False)
    art = Path(art)
    r0 = rss_mib()
    eng = DeployEngine(art, device="cpu", threads=args.threads)
    be = eng.backend
    if be.step_graph is None:
        raise SystemExit(f"{art} has no decoder_step.onnx ({be.manifest.get('decode_step')})")
    r1 = rss_mib()
    extra = open_step(art, be.manifest, be.providers, args.threads)  # what one step session holds
    r2 = rss_mib()
    del extra
    wb = weight_bytes(art / "decoder.onnx")["total"]
    report["software"] = software()
    report["artifact"] = dict(path=str(args.artifact or f"fp32 export of {args.model}"),
                              decode_step=be.manifest.get("decode_step"), decoder_weight_bytes=wb,
                              files={p.name: p.stat().st_size for p in sorted(art.iterdir()) if p.is_file()})
    report["rss_mib"] = dict(engine_with_step_graph=r1 - r0, step_session=r2 - r1,
                             how="RSS after malloc_trim; step_session = a second StepGraph opened on the same file")
    report["graph_nodes_after_ort_optimisation"] = dict(
        old=optimized_nodes(art / "decoder.onnx", args.threads), step=optimized_nodes(art / "decoder_step.onnx",
                                                                                     args.threads))
    report["floor"] = dict(bandwidth=f"triad_{bw['threads']}t", gbs=gbs, bytes="decoder weights + 2*layers*kv_heads*"
                           "head_dim*L*4 (one embedding row left out)")
    report["kv_sweep"] = sweep(be, be.step_graph, lengths, wb, gbs, args.reps)
    report["end_to_end"] = end_to_end(eng, fixture_image((640, 360), seed=11), args.steps, max(args.reps // 2, 1))
    report["load_average_after"] = os.getloadavg()
    if tmp is not None:
        tmp.cleanup()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"decode_step_{args.tag}.json").write_text(json.dumps(report, indent=2) + "\n")
    print(summary(report))
    return 0


def summary(r: dict) -> str:
    lines = [f"{r['machine']['cpu_model']} ({', '.join(r['machine']['cpu_features'])}), {r['threads']} thread(s), "
             f"triad {r['floor']['gbs']:.1f} GB/s, load {r['load_average'][0]:.1f} -> {r['load_average_after'][0]:.1f}"
             + (f" ({r['note']})" if r.get("note") else "")]
    for row in r["kv_sweep"]:
        o, s = row["old"], row["step"]
        lines.append(f"KV {row['kv_len']:>5}: old {o['ms_per_token']:.2f} ms ({o['x_floor']:.2f}x floor), step "
                     f"{s['ms_per_token']:.2f} ms ({s['x_floor']:.2f}x), floor {row['floor_ms']:.2f} ms, "
                     f"{row['speedup']:.2f}x faster")
    e = r["end_to_end"]
    lines.append(f"driver decode stage: old {e['old']['ms_per_token']:.2f} ms/token, step "
                 f"{e['step']['ms_per_token']:.2f} ms/token, same tokens: {e['same_tokens']}")
    n = r["graph_nodes_after_ort_optimisation"]
    lines.append(f"nodes after ORT optimisation: old {n['old']['nodes']}, step {n['step']['nodes']}; "
                 f"step session RSS +{r['rss_mib']['step_session']:.0f} MiB")
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
