"""Time the fused reasoner kernel against PyTorch on the same math; builds nothing.

CPU (default): edgevr._C fp32/bf16 vs eager PyTorch (kernels.reasoner_reference) vs torch.compile of it, at a small
shape and the Qwen2.5-VL-7B shape (d=3584, T=299, n=4, V=1280, P=4T). Reports the median ms, GFLOP/s, the
fraction of a measured matmul roofline (torch.matmul fp32 GFLOP/s of a big square GEMM) and the max-abs error
against an fp64 reference.

--device cuda: edgevr._C_cuda (no torch needed; with a CUDA torch also the torch op on CUDA tensors vs eager/cuBLAS) with weights resident on the GPU (uploaded once by a PackedReasoner;
the timed loop runs on device pointers), after a parity check against an
fp64 numpy reference on the CPU: the kernel's error must be <= 2x that of the same math in numpy at the working
precision (fp32, or bf16 rounding after every op). Exits 1 if parity fails.

  python benchmarks/bench_kernels.py [--device cpu|cuda] [--json PATH] [--shapes small,7b] [--no-compile]
      [--dtypes fp32,bf16] [--int8] [--reps N] [--baseline-so OLD_C.so]

CPU rows: edgevr._C (a PackedReasoner, numpy arrays: the deploy runtime's path), torch op
(torch.ops.edgevr.reasoner_fused, by address), torch eager, numpy unfused (numpy matmuls + elementwise, fp32),
with --int8 edgevr._C on int8 weights (row scales; its error vs fp64 is the quantisation's), optionally an older
edgevr._C build; all interleaved round by round, with a COOLDOWN_S pause before each timed call (so no thread pool
is still spinning from the previous one; the machine may be shared: compare rows of one run, meta.ratios).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from edgevr import kernels_np  # noqa: E402

SHAPES = {  # name: (T, d, n, V, reps)
    "small": (64, 512, 4, 256, 20),
    "small-preset": (299, 512, 4, 384, 20),  # the small-qwen2.5-vl preset's reasoner (640x360 frame)
    "7b": (299, 3584, 4, 1280, 3),
}
KEYS = ("w1", "b1", "w2", "b2", "wp", "bp", "wg", "bg", "wu", "bu")
# Before each timed call: the previous implementation's thread pool (numpy's OpenBLAS, torch's OpenMP) busy-waits for
# a while after its work and would take the cores from the next one (measured: 2x on the 20 ms small-preset shape).
COOLDOWN_S = 0.2


def flops(T, d, n, V):
    H = 2 * d
    return 2 * T * (d * H + H * H + H * d + d * d + d * n * V)


def median_s(fn, reps, warmup=1, sync=None):
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        if sync:
            sync()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def make_inputs(T, d, n, V, seed=0):
    """fp32 numpy inputs at nn.Linear scale; a Qwen-like 2x2 merge map (patch p -> token p // n, slot p % n)."""
    rng = np.random.default_rng(seed)
    H = 2 * d

    def lin(o, i):
        b = i**-0.5
        return rng.uniform(-b, b, (o, i)).astype(np.float32), rng.uniform(-b, b, o).astype(np.float32)

    w = {}
    for name, (o, i) in zip(("1", "2", "p", "g", "u"), [(H, d), (H, H), (d, H), (d, d), (n * V, d)]):
        w["w" + name], w["b" + name] = lin(o, i)
    z = rng.standard_normal((T, d), dtype=np.float32)
    pe = 0.05 * rng.standard_normal((n * T, V), dtype=np.float32)  # small next to the hint: its errors show
    tok, slot = np.repeat(np.arange(T), n), np.tile(np.arange(n), T)
    return z, w, tok, slot, pe


def to_bf16_bits(a):
    """Round-to-nearest-even fp32 -> bf16 bits (uint16)."""
    u = np.ascontiguousarray(a, dtype=np.float32).view(np.uint32).astype(np.uint64)
    return ((u + 0x7FFF + ((u >> 16) & 1)) >> 16).astype(np.uint16)


def from_bf16_bits(b):
    return (b.astype(np.uint32) << 16).view(np.float32)


_erf = np.frompyfunc(math.erf, 1, 1)


def reference_np(z, w, tok, slot, pe, dtype):
    """The op in numpy: 'fp64', 'fp32', or 'bf16' (fp32 math, every intermediate rounded to bf16 like eager bf16)."""
    work = np.float64 if dtype == "fp64" else np.float32
    q = (lambda x: from_bf16_bits(to_bf16_bits(x))) if dtype == "bf16" else (lambda x: x.astype(work))
    z, pe = q(z), q(pe)
    w = {k: q(v) for k, v in w.items()}

    def lin(x, k):
        return q(q(x @ w["w" + k].T) + w["b" + k])

    x = lin(z, "1")
    h = q(0.5 * x * (1 + _erf(x / math.sqrt(2)).astype(work)))
    m = lin(lin(h, "2"), "p")
    r = q(q(1 / (1 + np.exp(-lin(z, "g")))) * m)
    u = lin(r, "u").reshape(z.shape[0], -1, pe.shape[1])
    return q(pe + u[tok, slot]).astype(np.float64)


def erf_np(x):
    """Abramowitz-Stegun 7.1.26 in numpy (the erf PyTorch's vectorised CPU GELU and edgevr._C use)."""
    a = np.abs(x)
    t = 1.0 / (1.0 + 0.3275911 * a)
    y = 1.0 - (((((1.061405429 * t - 1.453152027) * t) + 1.421413741) * t - 0.284496736) * t + 0.254829592) * t \
        * np.exp(-a * a)
    return np.copysign(y, x)


def numpy_unfused(z, w, tok, slot, pe):
    """The op as a numpy-only deploy runtime would run it: numpy's matmuls (its own OpenBLAS) and elementwise."""
    x = z @ w["w1"].T
    x += w["b1"]
    h = 0.5 * x * (1.0 + erf_np(x * np.float32(0.7071067811865476)))
    m = (h @ w["w2"].T + w["b2"]) @ w["wp"].T + w["bp"]
    g = 1.0 / (1.0 + np.exp(-(z @ w["wg"].T + w["bg"])))
    u = ((g * m) @ w["wu"].T + w["bu"]).reshape(z.shape[0], -1, pe.shape[1])
    return pe + u[tok, slot]


def fp32_roofline():
    import torch

    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    s = median_s(lambda: torch.matmul(a, b), 5, warmup=2)
    return 2 * 2048**3 / s / 1e9


def load_baseline(path):
    """An older build of edgevr._C (e.g. main's), loaded beside this one for a before/after in the same run."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("_C", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def bench_cpu(shapes, use_compile, dtypes, reps_override=None, baseline=None, int8=False):
    """Every implementation runs once per round, round after round (interleaved, the order rotated each round),
    so load on this shared machine hits all of them alike; each row is the median over the rounds, ratios are
    from the same run."""
    import torch

    from edgevr import kernels

    if not kernels.HAVE_C:
        sys.exit(f"edgevr._C cannot run: {kernels_np.C_ERROR}")
    old = load_baseline(baseline) if baseline else None
    roof = fp32_roofline()
    rows, ratios = [], []
    for name in shapes:
        T, d, n, V, reps = SHAPES[name]
        reps = reps_override or reps
        z, w, tok, slot, pe = make_inputs(T, d, n, V)
        fl = flops(T, d, n, V)
        targs = [torch.from_numpy(z)] + [torch.from_numpy(w[k]) for k in KEYS]
        targs += [torch.from_numpy(tok), torch.from_numpy(slot), torch.from_numpy(pe)]
        want = kernels.reasoner_reference(*[a.double() if a.is_floating_point() else a for a in targs]).numpy()
        compiled = torch.compile(kernels.reasoner_reference) if use_compile else None
        for dtype in dtypes:
            tt = [a.to(torch.bfloat16) if dtype == "bf16" and a.is_floating_point() else a for a in targs]
            na = [a.view(torch.uint16).numpy() if a.dtype == torch.bfloat16 else a.numpy() for a in tt]
            out = np.empty_like(na[-1])
            pack = kernels_np.PackedReasoner(dict(zip(KEYS, na[1:11])))
            impls = {
                "edgevr._C": lambda: pack.run(na[0], na[11], na[12], na[13], out),
                "torch op": lambda: torch.ops.edgevr.reasoner_fused(*tt),
                "torch eager": lambda: kernels.reasoner_reference(*tt),
            }
            if dtype == "fp32":
                impls["numpy unfused"] = lambda: numpy_unfused(z, w, tok, slot, pe)
                if int8:  # int8 matrices + row scales, fp32 elsewhere; its error vs fp64 is the quantisation's
                    pack8 = kernels_np.PackedReasoner(dict(zip(KEYS, na[1:11])), int8=True)
                    out8 = np.empty_like(out)
                    impls["edgevr._C int8 weights"] = lambda: pack8.run(na[0], na[11], na[12], na[13], out8)
            if old is not None:
                out_old = np.empty_like(out)
                impls["edgevr._C (baseline build)"] = lambda: old.reasoner_fused_out(*na, out_old)
            if compiled is not None:
                impls["torch.compile"] = lambda: compiled(*tt)
            first, errs, times = {}, {}, {k: [] for k in impls}
            for impl, fn in impls.items():
                t0 = time.perf_counter()
                res = fn()  # warm-up (and compilation) run, also used for the error
                first[impl] = time.perf_counter() - t0
                if isinstance(res, np.ndarray):
                    res = torch.from_numpy(res.copy()).view(torch.bfloat16 if dtype == "bf16" else torch.float32)
                errs[impl] = float(np.abs(res.double().numpy() - want).max())
            order = list(impls)
            for i in range(reps):  # rotate the order each round: no row always follows the same neighbour
                for impl in order[i % len(order):] + order[:i % len(order)]:
                    fn = impls[impl]
                    time.sleep(COOLDOWN_S)
                    t0 = time.perf_counter()
                    fn()
                    times[impl].append(time.perf_counter() - t0)
            med = {k: statistics.median(v) for k, v in times.items()}
            for impl in impls:
                s = med[impl]
                rows.append(dict(shape=name, T=T, d=d, n=n, V=V, impl=impl, dtype=dtype, ms=s * 1e3,
                                 gflops=fl / s / 1e9, roofline_frac=fl / s / 1e9 / roof, max_err_vs_fp64=errs[impl],
                                 first_call_s=first[impl], reps=reps, all_ms=[t * 1e3 for t in times[impl]]))
                print(f"  {name} {impl} {dtype}: {s * 1e3:.1f} ms", file=sys.stderr)
            ratios.append(dict(shape=name, dtype=dtype, **{
                f"edgevr._C_speedup_vs_{k.replace(' ', '_')}": med[k] / med["edgevr._C"] for k in impls
                if k != "edgevr._C"}))
    return rows, {"roofline": "torch.matmul fp32 2048^3", "roofline_gflops": roof, "torch": torch.__version__,
                  "threads": torch.get_num_threads(), "blas": kernels_np._C.blas_config(), "ratios": ratios,
                  "timing": f"interleaved rounds, {COOLDOWN_S} s pause before each call, median per implementation"}


def bench_cuda(shapes):
    cuda = kernels_np._C_cuda
    if cuda is None:
        sys.exit("edgevr._C_cuda is not built: EDGEVR_CUDA=ON pip install -e .")
    if cuda.device_count() == 0:
        sys.exit("edgevr._C_cuda: no CUDA device")
    rows, ok = [], True
    for name in shapes:
        T, d, n, V, reps = SHAPES[name]
        reps = max(reps, 20)
        z, w, tok, slot, pe = make_inputs(T, d, n, V)
        fl = flops(T, d, n, V)
        want = reference_np(z, w, tok, slot, pe, "fp64")
        for dtype in ("fp32", "bf16"):
            cv = to_bf16_bits if dtype == "bf16" else (lambda a: a)
            arrs = [cv(z)] + [cv(w[k]) for k in KEYS] + [tok, slot, cv(pe)]
            t0 = time.perf_counter()
            pack = kernels_np.PackedReasoner(dict(zip(KEYS, arrs[1:11])), device="cuda")  # uploads once
            upload_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            got = pack.run(arrs[0], tok, slot, arrs[-1])
            host_s = time.perf_counter() - t0
            got = from_bf16_bits(got) if dtype == "bf16" else got
            err = float(np.abs(got.astype(np.float64) - want).max())
            ref_err = float(np.abs(reference_np(z, w, tok, slot, pe, dtype) - want).max())
            passed = err <= 2 * max(ref_err, 1e-7)
            ok &= passed
            ptrs = []
            for a in arrs:
                ptrs.append(cuda.malloc(a.nbytes))
                cuda.to_device(a, ptrs[-1])
            out_ptr = cuda.malloc(arrs[-1].nbytes)
            dev = cuda.ReasonerPack.from_ptrs(*ptrs[1:11], d=d, H=2 * d, nV=n * V, bf16=dtype == "bf16")
            run = lambda: dev.run_ptr(ptrs[0], ptrs[11], ptrs[12], ptrs[13], out_ptr, T=T, P=len(tok), V=V,
                                      idx64=True)
            s = median_s(run, reps, warmup=2, sync=cuda.synchronize)
            del dev
            for p in ptrs + [out_ptr]:
                cuda.free(p)
            rows.append(dict(shape=name, T=T, d=d, n=n, V=V, impl="edgevr._C_cuda", dtype=dtype, ms=s * 1e3,
                             gflops=fl / s / 1e9, roofline_frac=None, max_err_vs_fp64=err,
                             numpy_ref_err=ref_err, parity_ok=passed, host_path_ms=host_s * 1e3,
                             upload_ms=upload_s * 1e3))
            print(f"  {name} cuda {dtype}: {s * 1e3:.2f} ms, err {err:.3g} (numpy {dtype} {ref_err:.3g})",
                  file=sys.stderr)
    torch_rows, torch_ok = bench_cuda_torch_op(shapes)
    return rows + torch_rows, {"parity_ok": ok and torch_ok}


def bench_cuda_torch_op(shapes):
    """The device-aware torch op on CUDA tensors (edgevr._C_cuda by address, on torch's current stream) against
    eager PyTorch (cuBLAS) on the same tensors; parity bound: 2x eager's own error vs an fp64 reference."""
    try:
        import torch

        from edgevr import kernels
    except ImportError as e:
        print(f"  torch op on CUDA: skipped ({e})", file=sys.stderr)
        return [], True
    if not torch.cuda.is_available():
        print("  torch op on CUDA: skipped (torch has no CUDA)", file=sys.stderr)
        return [], True
    rows, ok = [], True
    for name in shapes:
        T, d, n, V, reps = SHAPES[name]
        z, w, tok, slot, pe = make_inputs(T, d, n, V)
        args = [torch.from_numpy(a).cuda() for a in [z] + [w[k] for k in KEYS] + [tok, slot, pe]]
        want = kernels.reasoner_reference(*[a.double() if a.is_floating_point() else a for a in args])
        fl = flops(T, d, n, V)
        for dtype in (torch.float32, torch.bfloat16):
            tt = [a.to(dtype) if a.is_floating_point() else a for a in args]
            sync = torch.cuda.synchronize
            for impl, fn in [("torch op (edgevr._C_cuda)", lambda: torch.ops.edgevr.reasoner_fused(*tt)),
                             ("torch eager (cuBLAS)", lambda: kernels.reasoner_reference(*tt))]:
                err = (fn().double() - want).abs().max().item()
                s = median_s(fn, max(reps, 20), warmup=2, sync=sync)
                rows.append(dict(shape=name, T=T, d=d, n=n, V=V, impl=impl, dtype=str(dtype).split(".")[-1],
                                 ms=s * 1e3, gflops=fl / s / 1e9, roofline_frac=None, max_err_vs_fp64=err))
            eager_err = rows[-1]["max_err_vs_fp64"]
            passed = rows[-2]["max_err_vs_fp64"] <= 2 * max(eager_err, 2 * torch.finfo(dtype).eps *
                                                            want.abs().max().item())
            rows[-2]["parity_ok"] = passed
            ok &= passed
            print(f"  {name} torch op cuda {dtype}: {rows[-2]['ms']:.2f} ms (eager {rows[-1]['ms']:.2f} ms), "
                  f"err {rows[-2]['max_err_vs_fp64']:.3g} (eager {eager_err:.3g})", file=sys.stderr)
    return rows, ok


def markdown(rows):
    lines = ["| shape | impl | dtype | ms | GFLOP/s | roofline | max err vs fp64 |", "|---|---|---|---:|---:|---:|---:|"]
    for r in rows:
        frac = "" if r["roofline_frac"] is None else f"{r['roofline_frac']:.2f}"
        lines.append(f"| {r['shape']} | {r['impl']} | {r['dtype']} | {r['ms']:.2f} | {r['gflops']:.1f} | {frac} | "
                     f"{r['max_err_vs_fp64']:.2e} |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    ap.add_argument("--shapes", default="small,7b")
    ap.add_argument("--no-compile", action="store_true", help="skip torch.compile (CPU)")
    ap.add_argument("--dtypes", default="fp32,bf16", help="CPU: comma-separated fp32,bf16")
    ap.add_argument("--int8", action="store_true", help="CPU: also time the int8-weight pack beside fp32")
    ap.add_argument("--reps", type=int, help="rounds per shape (default: per shape)")
    ap.add_argument("--baseline-so", help="CPU: an older edgevr._C build to time alongside (before/after)")
    ap.add_argument("--json", help="write the results here")
    a = ap.parse_args(argv)
    shapes = [s for s in a.shapes.split(",") if s]
    for s in shapes:
        if s not in SHAPES:
            ap.error(f"unknown shape {s!r}; choose from {', '.join(SHAPES)}")
    if a.device == "cpu":
        rows, meta = bench_cpu(shapes, not a.no_compile, [t for t in a.dtypes.split(",") if t], a.reps,
                               a.baseline_so, a.int8)
    else:
        rows, meta = bench_cuda(shapes)
    meta.update(device=a.device, machine=_cpu_name(), cpus=_cpu_count(), loadavg_after=os.getloadavg(),
                command="python " + " ".join([sys.argv[0]] + (argv if argv is not None else sys.argv[1:])))
    print(markdown(rows))
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")
    return 0 if meta.get("parity_ok", True) else 1


def _cpu_name():
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _cpu_count():
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()


if __name__ == "__main__":
    sys.exit(main())
