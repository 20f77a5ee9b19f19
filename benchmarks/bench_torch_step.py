"""Decode ms/token of the torch backend's steps -- eager (transformers' forward), native (the hand-fused kernel,
EngineSpec(decode="native"), edgevr.nativestep) and compiled (EngineSpec(decode="compiled"), edgevr.compiled) --
at several KV lengths, against the bandwidth floor; and the compile's cold and warm cost.

    python benchmarks/bench_torch_step.py [--model small-qwen2.5-vl] [--kv-lengths 100,744,3000] [--reps 5]
                                          [--threads 1] [--variants no_freezing,capacity] [--no-compile]
                                          [--no-first-step] [--note TEXT] [--tag cpu]

Step: one token (batch 1) on a KVCache of L columns of random keys/values, cropped back to L after each step, so
every step reads L columns (--batch rows of them); ms/step is the median of --reps rounds of 10 steps, the steps interleaved in each
round. floor = (the LLM weights a step reads + the KV bytes of L columns) / the triad bandwidth at --threads, both
as benchmarks/bench_bandwidth.py computes them; the triad is read again in every round, right before its steps
(this box's bandwidth drifts over minutes), and x_floor is the median of the rounds' ratios. Driver: the fast loop with 16 teacher-forced decode steps, ms/token
from the driver's "decode" stage, per step kind. --no-compile leaves the compiled step (and its fresh-process
probes) out. Compile: the first compiled step's latency in a fresh process
on an empty inductor cache (cold) and again in a second fresh process on the cache the first one filled (warm),
with and without freezing, next to a fresh process's first eager step, with each process's peak RSS. --variants
also times other CompileConfigs: no_freezing (the weights stay parameters, no prepacked copy), capacity (attend
over the whole buffer under a mask), capacity_static (that, one graph per capacity). Writes torch_step_<tag>.json
into --out.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from bench_bandwidth import PROMPT, _kv_bytes, _llm_weight_bytes_torch, stream  # noqa: E402


def kv_geometry(bb) -> tuple[int, int, int]:
    tc = bb.text_config
    return (tc.num_hidden_layers, tc.num_key_value_heads,
            getattr(tc, "head_dim", None) or tc.hidden_size // tc.num_attention_heads)


def random_cache(be, L: int, seed: int = 0, batch: int = 1):
    """A KVCache of L columns of random keys/values, and the Seq of a text token after them (`batch` rows)."""
    import torch

    from edgevr.driver import Seq

    n_layers, heads, dim = kv_geometry(be.bb)
    g, cache = torch.Generator().manual_seed(seed), be.new_cache()
    for i in range(n_layers):
        cache.update(*(torch.randn(batch, heads, L, dim, generator=g) for _ in range(2)), i)
    mask = np.ones((batch, L + 1), dtype=np.int64)
    pos = np.broadcast_to(np.arange(L + 1, dtype=np.int64), (batch, L + 1)).copy()
    pos = np.broadcast_to(pos, (3, batch, L + 1)).copy() if be.bb.mrope else pos
    return cache, Seq(np.zeros((batch, L + 1), dtype=np.int64), mask, pos, L)


def time_step(step, be, cache, seq, L: int, n: int = 10) -> float:
    t = time.perf_counter()
    for _ in range(n):
        step(seq, [1] * seq.ids.shape[0], cache)
        be.crop(cache, L)
    return (time.perf_counter() - t) / n * 1e3


class TriadProbe:
    """torch's triad on --mib arrays (the floor's bandwidth, as bench_bandwidth.stream measures it), one best-of-2
    reading per call: the box's bandwidth drifts by tens of percent over minutes, so each round gets its own."""

    def __init__(self, mib: int):
        import torch

        n = mib * 2**20 // 8
        self.n, self.add = n, torch.add
        self.a, self.b, self.c = torch.zeros(n, dtype=torch.float64), torch.ones(n, dtype=torch.float64), \
            torch.full((n,), 2.0, dtype=torch.float64)
        self()

    def __call__(self) -> float:
        ts = []
        for _ in range(2):
            t = time.perf_counter()
            self.add(self.b, self.c, alpha=3.0, out=self.a)
            ts.append(time.perf_counter() - t)
        return 24 * self.n / min(ts) / 1e9


def step_sweep(be, lengths, weight_bytes: int, probe: TriadProbe, reps: int, variants: dict,
               batch: int = 1) -> list[dict]:
    """Per length: each round times every step (10 steps each) and reads the triad right before them; x_floor is
    the median over rounds of (the step's ms / that round's floor)."""
    import torch

    rows = []
    for L in lengths:
        steps = {"eager": be.eager_step, **variants}
        # a cache each: a tensor keeps the dynamic mark one variant puts on it, which another must not see
        caches = {k: random_cache(be, L, batch=batch) for k in steps}
        for k, fn in steps.items():  # compile (or load) and warm up at this capacity
            time_step(fn, be, *caches[k], L, n=2)
        times, floors = {k: [] for k in steps}, []
        kv = _kv_bytes(*kv_geometry(be.bb), L) * batch
        graphs = torch._dynamo.utils.counters["stats"]["unique_graphs"]
        for _ in range(reps):
            floors.append((weight_bytes + kv) / (probe() * 1e9) * 1e3)
            for k, fn in steps.items():
                times[k].append(time_step(fn, be, *caches[k], L))
        cache = caches["eager"][0]
        row = dict(kv_len=L, batch=batch, capacity=cache.layers[0]._k.shape[-2], kv_bytes=kv,
                   floor_ms=statistics.median(floors), floor_ms_runs=floors,
                   graphs_while_timing=torch._dynamo.utils.counters["stats"]["unique_graphs"] - graphs)
        for k, ts in times.items():
            ratios = [t / f for t, f in zip(ts, floors)]
            row[k] = dict(ms_per_step=statistics.median(ts), ms_runs=ts, x_floor=statistics.median(ratios),
                          x_floor_runs=ratios)
        row["speedup"] = {k: statistics.median([e / t for e, t in zip(times["eager"], times[k])]) for k in variants}
        rows.append(row)
        print(f"KV {L}: floor {row['floor_ms']:.2f} ms; " + ", ".join(
            f"{k} {row[k]['ms_per_step']:.2f} ms ({row[k]['x_floor']:.2f}x)" for k in steps), file=sys.stderr)
    return rows


def driver_decode(engines: dict, reps: int, steps: int = 16) -> dict:
    """engines: name -> engine ("eager" first); the loop's decode ms/token on one frame, and whether each engine's
    greedy tokens are the eager engine's."""
    from edgevr.export import fixture_image

    frame = fixture_image((640, 360), seed=11)
    first = engines["eager"].answer(frame, PROMPT, mode="loop", max_new_tokens=4)
    forced = (first.tokens * (steps + 1))[: steps + 1]
    out = {}
    for name, e in engines.items():
        out[name] = dict(tokens=e.answer(frame, PROMPT, mode="loop", force_tokens=forced).tokens, ms_runs=[])
    for _ in range(reps):
        for name, e in engines.items():
            out[name]["ms_runs"].append(e.answer(frame, PROMPT, mode="loop", force_tokens=forced)
                                        .timings_ms["decode"] / steps)
    for v in out.values():
        v["ms_per_token"] = statistics.median(v["ms_runs"])
    want = out["eager"]["tokens"]
    out["same_tokens"] = {k: out[k].pop("tokens") == want for k in list(out)}
    return out


def own_code(cls, name: str):
    """cls with a forward of its own code object: dynamo keeps graphs per code object and does not guard on the
    CompileConfig, so a variant on the same backbone would otherwise run the first variant's graph."""
    f = cls.forward
    g = types.FunctionType(f.__code__.replace(co_name=f"forward_{name}"), f.__globals__, f"forward_{name}",
                           f.__defaults__, f.__closure__)
    return type(f"{cls.__name__}_{name}", (cls,), {"forward": g})


def first_step(model: str, threads: int, compiled: bool, freezing: bool = True, L: int = 744) -> dict:
    """In this (fresh) process: load, then one step on an L-column cache; seconds of each."""
    import torch

    torch.set_num_threads(threads)
    from edgevr.compiled import CompileConfig, CompiledStep
    from edgevr.engine import EngineSpec, open_engine

    t = time.perf_counter()
    eng = open_engine(EngineSpec(model=model, reasoner=None, decode="compiled" if compiled else "eager"))
    if compiled and not freezing:
        be = eng.backend
        be.fast = CompiledStep(be.bb, be.eager_step, CompileConfig(freezing=False))
    load = time.perf_counter() - t
    cache, seq = random_cache(eng.backend, L)
    t = time.perf_counter()
    eng.backend.step(seq, [1], cache)
    first = time.perf_counter() - t
    import resource

    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return dict(load_s=load, first_step_s=first, kv_len=L, peak_rss_mib=rss,
                compiled_ok=None if not compiled else eng.backend.fast.failed is None)


def fresh_process(args, compiled: bool, cache_dir: str, freezing: bool = True) -> dict:
    env = dict(os.environ, EDGEVR_INDUCTOR_CACHE=cache_dir, OMP_NUM_THREADS=str(args.threads or 1))
    env.pop("TORCHINDUCTOR_CACHE_DIR", None)
    cmd = [sys.executable, __file__, "--first-step", "--model", args.model, "--threads", str(args.threads or 1)]
    t = time.perf_counter()
    cmd += (["--compiled"] if compiled else []) + ([] if freezing else ["--no-freezing"])
    out = subprocess.run(cmd, env=env, capture_output=True, text=True,
                         check=True)
    row = json.loads(out.stdout.strip().splitlines()[-1])
    row["process_s"] = time.perf_counter() - t
    return row


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", default="small-qwen2.5-vl")
    p.add_argument("--kv-lengths", default="100,744,3000")
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--mib", type=int, default=256, help="triad array size")
    p.add_argument("--variants", default="no_freezing,capacity", help="other CompileConfigs to time (see above)")
    p.add_argument("--no-compile", action="store_true", help="time eager and native only")
    p.add_argument("--no-first-step", action="store_true", help="skip the fresh-process first-step probes")
    p.add_argument("--batch", type=int, default=1, help="rows per step (the floor counts every row's KV)")
    p.add_argument("--note", default="", help="a line about the machine kept in the JSON")
    p.add_argument("--tag", default="cpu")
    p.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"))
    p.add_argument("--first-step", action="store_true", help=argparse.SUPPRESS)  # the fresh-process probe
    p.add_argument("--compiled", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--no-freezing", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    import torch

    if args.first_step:
        print(json.dumps(first_step(args.model, args.threads or 1, args.compiled, not args.no_freezing)))
        return 0
    if args.threads:
        torch.set_num_threads(args.threads)
    threads = torch.get_num_threads()
    from edgevr.benchlib.env import cpu_features, machine_info
    from edgevr.compiled import CompileConfig, CompiledStep
    from edgevr.engine import EngineSpec, open_engine

    compile_rows = {}
    if not (args.no_compile or args.no_first_step):
        for freezing, tail in ((True, ""), (False, "_no_freezing")):  # cold, then warm: fresh processes, a new cache
            with tempfile.TemporaryDirectory() as tmp:
                compile_rows["cold" + tail] = fresh_process(args, True, tmp, freezing)
                compile_rows["warm" + tail] = fresh_process(args, True, tmp, freezing)
        compile_rows["eager"] = fresh_process(args, False, tempfile.gettempdir())
    for k, r in compile_rows.items():
        print(f"first step, {k}: {r['first_step_s']:.2f} s (process {r['process_s']:.1f} s)", file=sys.stderr)
    bw = [stream(args.mib, reps=3, threads=threads)]
    eager = open_engine(EngineSpec(model=args.model, reasoner="random:0"))
    engines = {"eager": eager}
    for kind in ("native",) + (() if args.no_compile else ("compiled",)):
        engines[kind] = open_engine(EngineSpec(model=args.model, decode=kind), bb=eager.bb, reasoner=eager.reasoner)
    configs = dict(no_freezing=CompileConfig(freezing=False), capacity=CompileConfig(shape="capacity"),
                   capacity_static=CompileConfig(shape="capacity", dynamic=False))
    variants = {k: e.backend.fast for k, e in engines.items() if k != "eager"}
    for name in filter(None, "" if args.no_compile else args.variants.split(",")):
        variants[name] = own_code(CompiledStep, name)(eager.bb, eager.backend.eager_step, configs[name])
    wb = _llm_weight_bytes_torch(eager.bb)
    lengths = [int(x) for x in args.kv_lengths.split(",")]
    sweep = step_sweep(eager.backend, lengths, wb, TriadProbe(args.mib), args.reps, variants, args.batch)
    bw.append(stream(args.mib, reps=3, threads=threads))
    drive = driver_decode(engines, args.reps)
    print("driver decode: " + ", ".join(f"{k} {drive[k]['ms_per_token']:.2f}" for k in engines) +
          f" ms/token, same tokens {drive['same_tokens']}", file=sys.stderr)
    res = dict(model=args.model, threads=threads, note=args.note, machine=machine_info("cpu"),
               cpu_features=cpu_features(), bandwidth=bw, weight_bytes=wb, first_step=compile_rows,
               kv_sweep=sweep, driver_decode=drive,
               configs={k: str(getattr(v, "cfg", "native")) for k, v in variants.items()},
               fast_failed={k: v.failed for k, v in variants.items()},
               graphs=torch._dynamo.utils.counters["stats"]["unique_graphs"])
    out = Path(args.out) / f"torch_step_{args.tag}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1))
    print(out, file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
