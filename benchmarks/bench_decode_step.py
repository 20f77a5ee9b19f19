"""Decode ms/token on the old graph (decoder.onnx: the KV concatenated every step) vs the step graph
(decoder_step.onnx: T=1, GroupQueryAttention writing the KV in place), at several KV lengths, against the
memory-bandwidth floor (weights + KV bytes / benchmarks/bench_bandwidth.py's triad at the same thread count).

    python benchmarks/bench_decode_step.py [--model small-qwen2.5-vl] [--artifact DIR] [--threads 1]
                                           [--kv-lengths 100,744,3000,6000] [--reps 5] [--tag cpu] [--sharing]

Per KV length L: one engine step (OnnxBackend.step: embedding, masks, the graph) on a random cache of L columns,
repeated on the same L (the old path is handed the same dict each time; the step graph's KvBuffers is reset to L
columns), median over --reps rounds of 10 steps, old, step and -- where the artifact has it (fp32) -- the native
step (the hand-fused kernel, manifest.native_decode) interleaved, the triad read again before each round. Also: the driver's decode stage on one
frame (the fast loop, --steps teacher-forced tokens), the step session's extra RSS, and the node counts of both
graphs after ORT's optimisations. --sharing: also the ways the two sessions could hold the weights of
decoder.onnx.data (SHARING), each one's RSS (a fresh process each) and its step and prefill ms (interleaved, the
first KV length). Writes decode_step_<tag>.json into --out.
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


def sweep(be, step_graph, native, lengths, weight_bytes: int, probe, reps: int) -> list[dict]:
    """old, step and (where the artifact has it) native interleaved in each round, the triad read right before the
    round (this box's bandwidth drifts); x_floor is the median of the rounds' ratios."""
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

        def nat():
            be.native = native
            kv.n = L
            be.step(seq, token, kv)
            be.native = None

        paths = [("old", old), ("step", new)] + ([("native", nat)] if native is not None else [])
        times, floors = {name: [] for name, _ in paths}, []
        kvb = _kv_bytes(be.bb["n_layers"], be.bb["n_kv_heads"], be.bb["head_dim"], L)
        for _ in range(reps + 1):
            floors.append((weight_bytes + kvb) / (probe() * 1e9) * 1e3)
            for name, fn in paths:
                t = time.perf_counter()
                for _ in range(10):
                    fn()
                times[name].append((time.perf_counter() - t) / 10 * 1e3)
        floors = floors[1:]  # the first round warms up
        row = dict(kv_len=L, kv_bytes=kvb, floor_ms=statistics.median(floors), floor_ms_runs=floors)
        for name, ts in times.items():
            ts = ts[1:]
            row[name] = dict(ms_per_token=statistics.median(ts), ms_runs=ts,
                             x_floor=statistics.median([t / f for t, f in zip(ts, floors)]))
        row["speedup"] = row["old"]["ms_per_token"] / row["step"]["ms_per_token"]
        if native is not None:
            row["native_vs_step"] = row["step"]["ms_per_token"] / row["native"]["ms_per_token"]
        rows.append(row)
        be.step_graph = step_graph
    return rows


def end_to_end(eng, frame, steps: int, reps: int, native=None) -> dict:
    """The driver's decode stage per token on one frame (fast loop): decoder.onnx, the step graph and (given) the
    native step, interleaved."""
    be, sg = eng.backend, eng.backend.step_graph
    first = eng.answer(frame, PROMPT, mode="loop", max_new_tokens=4)
    forced = (first.tokens * (steps + 1))[: steps + 1]
    paths = [("old", None, None), ("step", sg, None)] + ([("native", None, native)] if native is not None else [])
    out, tokens = {name: [] for name, _, _ in paths}, {}
    for _ in range(reps + 1):
        for name, graph, nat in paths:
            be.step_graph, be.native = graph, nat
            r = eng.answer(frame, PROMPT, mode="loop", force_tokens=forced)
            out[name].append(r.timings_ms["decode"] / steps)
            tokens[name] = r.tokens
    be.step_graph, be.native = sg, None
    return dict(steps=steps, same_tokens=tokens["old"] == tokens["step"],
                same_tokens_native=None if native is None else tokens["native"] == tokens["old"],
                **{k: dict(ms_per_token=statistics.median(v[1:]), ms_runs=v[1:]) for k, v in out.items()})


# Whether both sessions take decoder.onnx.data's tensors as OrtValues over one memory map of it
# (SessionOptions.add_initializer), and whether the decoder / the step session prepacks its MatMul weights.
SHARING = {"own_copies": (False, True, True), "shared": (True, True, True),
           "shared_step_unpacked": (True, True, False), "shared_unpacked": (True, False, False)}
PREFILL = 64  # tokens of the prefill timed with each variant


def mapped(graph: Path, data: np.ndarray) -> dict:
    """OrtValues over `data` (decoder.onnx.data mapped), one per initializer of `graph` stored there."""
    import onnx
    import onnxruntime as ort
    from onnx.helper import tensor_dtype_to_np_dtype

    out = {}
    for t in onnx.load(str(graph), load_external_data=False).graph.initializer:
        ext = {e.key: e.value for e in t.external_data}
        if ext.get("location") == "decoder.onnx.data":
            a = data[int(ext["offset"]):int(ext["offset"]) + int(ext["length"])]
            out[t.name] = ort.OrtValue.ortvalue_from_numpy(a.view(tensor_dtype_to_np_dtype(t.data_type))
                                                           .reshape(tuple(t.dims)))
    return out


def sharing_sessions(art: Path, variant: str, threads: int):
    """(decoder.onnx's session, a StepGraph, what they must outlive), opened as SHARING[variant] says."""
    import onnxruntime as ort
    from edgevr.deploy.step import StepGraph, session_options

    share, *prepack = SHARING[variant]
    data = np.memmap(art / "decoder.onnx.data", dtype=np.uint8, mode="r") if share else None
    held, opts = [data], []
    for graph, packed in zip(("decoder.onnx", "decoder_step.onnx"), prepack):
        o = session_options(threads)
        if not packed:
            o.add_session_config_entry("session.disable_prepacking", "1")
        values = mapped(art / graph, data) if share else {}
        for name, v in values.items():
            o.add_initializer(name, v)
        held.append(values)
        opts.append(o)
    cpu = ["CPUExecutionProvider"]
    return ort.InferenceSession(str(art / "decoder.onnx"), opts[0], providers=cpu), \
        StepGraph(art / "decoder_step.onnx", opts[1], cpu), held


def _cache(be, L: int, seed: int = 0):
    from edgevr.deploy.step import KvBuffers

    rng = np.random.default_rng(seed)
    return KvBuffers.of({k: rng.standard_normal(a.shape[:2] + (L,) + a.shape[3:], dtype=np.float32)
                         for k, a in be.new_cache().items()}, L + 1)


def _use(be, dec, sg, kv, L: int):
    """One prefill of PREFILL tokens and 10 steps at L KV columns on these sessions: (prefill ms, step ms)."""
    be.decoder.sess, be.step_graph = dec, sg
    pseq, seq, token = _seq(be, PREFILL - 1), _seq(be, L), [be.bb["eos_ids"][0]]
    t = time.perf_counter()
    be.prefill(pseq, 0, PREFILL, None, None)
    t1 = time.perf_counter()
    for _ in range(10):
        kv.n = L
        be.step(seq, token, kv)
    return (t1 - t) * 1e3, (time.perf_counter() - t1) / 10 * 1e3


def variant_rss(art: Path, variant: str, threads: int, L: int) -> dict:
    """In this (fresh) process: the RSS a variant's two sessions add to an engine, opened and after one prefill
    and one round of steps."""
    from edgevr.deploy import DeployEngine

    be = DeployEngine(art, device="cpu", threads=threads).backend
    kv, _own = _cache(be, L), (be.decoder.sess, be.step_graph)  # the engine's sessions stay open
    r0 = rss_mib()
    dec, sg, _held = sharing_sessions(art, variant, threads)
    r1 = rss_mib()
    _use(be, dec, sg, kv, L)
    return dict(opened=r1 - r0, after_runs=rss_mib() - r0)


def sharing(be, art: Path, threads: int, L: int, reps: int) -> dict:
    import subprocess

    out = {}
    for v in SHARING:
        cmd = [sys.executable, __file__, "--artifact", str(art), "--threads", str(threads), "--kv-lengths", str(L),
               "--rss-of", v]
        out[v] = dict(rss_mib=json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout))
    held = {v: sharing_sessions(art, v, threads) for v in SHARING}
    kv = {v: _cache(be, L) for v in SHARING}
    times = {v: [] for v in SHARING}
    own = be.decoder.sess, be.step_graph
    for _ in range(reps + 1):
        for v, (dec, sg, _) in held.items():
            times[v].append(_use(be, dec, sg, kv[v], L))
    be.decoder.sess, be.step_graph = own
    for v, ts in times.items():
        out[v].update(prefill_ms=statistics.median(t[0] for t in ts[1:]),
                      step_ms=statistics.median(t[1] for t in ts[1:]), step_runs=[t[1] for t in ts[1:]])
    base = out["own_copies"]
    for row in out.values():
        row.update(step_vs_own=row["step_ms"] / base["step_ms"], prefill_vs_own=row["prefill_ms"] / base["prefill_ms"],
                   rss_vs_own_mib=row["rss_mib"]["after_runs"] - base["rss_mib"]["after_runs"])
    return dict(kv_len=L, prefill_tokens=PREFILL, variants=out,
                how="rss: a fresh process per variant, what its decoder + step sessions add to an engine "
                    "(malloc_trim'd VmRSS; the mapped file's pages count once); ms interleaved in one process")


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
    ap.add_argument("--sharing", action="store_true", help="also measure the weight-sharing variants (SHARING)")
    ap.add_argument("--rss-of", default=None, choices=list(SHARING), help=argparse.SUPPRESS)
    ap.add_argument("--out", default=str(HERE / "results"))
    args = ap.parse_args(argv)
    lengths = [int(x) for x in args.kv_lengths.split(",") if x]
    if args.rss_of:  # the child process of sharing()
        print(json.dumps(variant_rss(Path(args.artifact), args.rss_of, args.threads, lengths[0])))
        return 0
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
    if args.sharing and not (art / "decoder.onnx.data").is_file():
        raise SystemExit(f"--sharing: {art} has no decoder.onnx.data (exported before the graphs shared it)")
    r0 = rss_mib()
    eng = DeployEngine(art, device="cpu", threads=args.threads)
    be = eng.backend
    native = be.native  # the artifact's native step (fp32): timed as a third path
    be.drop_native()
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
    from bench_torch_step import TriadProbe

    report["kv_sweep"] = sweep(be, be.step_graph, native, lengths, wb, TriadProbe(args.mib), args.reps)
    if args.sharing:
        report["sharing"] = sharing(be, art, args.threads, lengths[0], args.reps)
    report["end_to_end"] = end_to_end(eng, fixture_image((640, 360), seed=11), args.steps, max(args.reps // 2, 1),
                                      native)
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
                     f"{row['speedup']:.2f}x faster" + (f"; native {row['native']['ms_per_token']:.2f} ms "
                                                         f"({row['native']['x_floor']:.2f}x)" if "native" in row
                                                         else ""))
    e = r["end_to_end"]
    lines.append(f"driver decode stage: old {e['old']['ms_per_token']:.2f} ms/token, step "
                 f"{e['step']['ms_per_token']:.2f} ms/token, same tokens: {e['same_tokens']}" +
                 (f"; native {e['native']['ms_per_token']:.2f} ms/token, same tokens: {e['same_tokens_native']}"
                  if "native" in e else ""))
    n = r["graph_nodes_after_ort_optimisation"]
    lines.append(f"nodes after ORT optimisation: old {n['old']['nodes']}, step {n['step']['nodes']}; "
                 f"step session RSS +{r['rss_mib']['step_session']:.0f} MiB")
    for v, row in (r.get("sharing") or {}).get("variants", {}).items():
        lines.append(f"{v:>20}: both sessions {row['rss_mib']['after_runs']:.0f} MiB ({row['rss_vs_own_mib']:+.0f}), "
                     f"step {row['step_ms']:.2f} ms ({row['step_vs_own']:.2f}x), prefill {PREFILL} tokens "
                     f"{row['prefill_ms']:.1f} ms ({row['prefill_vs_own']:.2f}x) at KV {r['sharing']['kv_len']}")
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
