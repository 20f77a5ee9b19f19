"""The GPU check's steps, each in its own process so one failure leaves the others' results (benchmarks/gpu_check.sh
runs them and merges one JSON).

    python benchmarks/gpu_check.py env                    --out part.json   # versions, GPU name, what is missing
    python benchmarks/gpu_check.py kernels                --out part.json   # bench_kernels.py --device cuda
    python benchmarks/gpu_check.py bench                  --out part.json   # edgevr bench, 7B shapes, bf16
    python benchmarks/gpu_check.py graphs                 --out part.json   # decode eager vs static vs CUDA graph
    python benchmarks/gpu_check.py merge  part1.json ...  --out gpu_check.json

EDGEVR_GPU_CHECK_DRY=1 runs every step at toy size on the CPU (tiny-qwen2.5-vl, fp32, one rep, no CUDA graph
capture), so the whole chain is exercised without a GPU (tests/test_speed.py does).
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import subprocess
import sys
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DRY = os.environ.get("EDGEVR_GPU_CHECK_DRY", "") not in ("", "0")
# The paper's Table 3 (RTX 3090, Qwen2.5-VL-7B, one 360p frame): plain model -> the visual-reasoner loop.
PAPER_TABLE3 = dict(gpu="RTX 3090", baseline_samples_per_s=4.24, loop_samples_per_s=1.27, baseline_peak_gb=15.9,
                    loop_peak_gb=16.32)
NEEDED = ("torch", "transformers", "tokenizers", "safetensors", "huggingface_hub", "accelerate", "peft", "numpy",
          "PIL", "jinja2", "tqdm", "onnxruntime", "scipy_openblas32", "edgevr", "edgevr._C", "edgevr._C_cuda")
MIN_VERSIONS = dict(transformers="5.25")


def settings() -> dict:
    if DRY:
        return dict(dry=True, device="cpu", dtype="fp32", model="tiny-qwen2.5-vl", size="640x360", reps=1, warmup=0,
                    tokens=4, graph_steps=4, kernel_args=["--device", "cpu", "--shapes", "small", "--dtypes", "fp32",
                                                          "--reps", "1", "--no-compile"])
    return dict(dry=False, device="cuda", dtype="bf16", model="qwen2.5-vl-7b", size="640x360", reps=5, warmup=2,
                tokens=8, graph_steps=64, kernel_args=["--device", "cuda", "--shapes", "small,small-preset,7b"])


def _version(mod) -> str | None:
    return getattr(mod, "__version__", None)


def step_env() -> dict:
    out = dict(python=platform.python_version(), platform=platform.platform(), dry_run=DRY, settings=settings(),
               modules={}, missing=[], too_old=[])
    for name in NEEDED:
        try:
            m = importlib.import_module(name)
            out["modules"][name] = _version(m) or "ok"
        except Exception as e:  # ImportError, or a broken install raising anything
            out["modules"][name] = None
            out["missing"].append(f"{name}: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}")
    for name, lo in MIN_VERSIONS.items():
        v = out["modules"].get(name)
        if v and tuple(int(x) for x in v.split(".")[:2]) < tuple(int(x) for x in lo.split(".")):
            out["too_old"].append(f"{name} {v} < {lo}")
    try:
        import torch

        out["cuda_available"] = torch.cuda.is_available()
        out["gpu"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
        out["torch_cuda"] = torch.version.cuda
        if torch.cuda.is_available():
            p = torch.cuda.get_device_properties(0)
            out["gpu_memory_gb"] = p.total_memory / 1e9
            out["gpu_capability"] = f"{p.major}.{p.minor}"
    except ImportError:
        pass
    try:
        out["nvidia_smi"] = subprocess.run(["nvidia-smi", "--query-gpu=name,driver_version,memory.total",
                                            "--format=csv,noheader"], capture_output=True, text=True,
                                           timeout=20).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        out["nvidia_smi"] = None
    return out


def step_kernels(tmp: Path) -> dict:
    s = settings()
    js = tmp / "kernels.json"
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_kernels.py"), *s["kernel_args"], "--json",
                        str(js)], capture_output=True, text=True, timeout=300)
    out = dict(rc=r.returncode, parity_ok=r.returncode == 0, tail=(r.stdout + r.stderr)[-3000:])
    if js.exists():
        out["result"] = json.loads(js.read_text())
    return out


def step_bench(tmp: Path) -> dict:
    s = settings()
    js = tmp / "bench.json"
    cmd = [sys.executable, "-m", "edgevr", "bench", "--model", s["model"], "--device", s["device"], "--dtype",
           s["dtype"], "--modes", "baseline,naive,loop", "--image-size", s["size"], "--reps", str(s["reps"]),
           "--warmup", str(s["warmup"]), "--max-new-tokens", str(s["tokens"]), "--max-seconds", "360", "--flops",
           "--json", str(js)]
    t = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=420, cwd=ROOT)
    out = dict(rc=r.returncode, command=" ".join(cmd[2:]), wall_s=time.perf_counter() - t,
               tail=(r.stdout + r.stderr)[-3000:])
    if not js.exists():
        return out
    rep = json.loads(js.read_text())
    modes = rep.get("modes", {})
    out["modes"] = {m: dict(p50_ms=v.get("latency_ms_p50"), samples_per_s=v.get("samples_per_s"),
                            peak_gb=(v.get("peak_mem_mb") or 0) / 1e3, tflops_per_sample=v.get("tflops_per_sample"),
                            decode_ms_per_token=v.get("decode_ms_per_token"), stages_ms=v.get("stages_ms"))
                    for m, v in modes.items()}
    out["machine"] = rep.get("machine")
    b, lp = out["modes"].get("baseline"), out["modes"].get("loop")
    if b and lp:
        out["table3"] = dict(
            paper=PAPER_TABLE3,
            ours=dict(gpu=(rep.get("machine") or {}).get("gpu"), baseline_samples_per_s=b["samples_per_s"],
                      loop_samples_per_s=lp["samples_per_s"], baseline_peak_gb=b["peak_gb"], loop_peak_gb=lp["peak_gb"]),
            paper_loop_slowdown=PAPER_TABLE3["baseline_samples_per_s"] / PAPER_TABLE3["loop_samples_per_s"],
            ours_loop_slowdown=b["samples_per_s"] / lp["samples_per_s"] if lp["samples_per_s"] else None)
    out["raw"] = rep
    return out


def step_graphs() -> dict:
    """Decode ms/token on the LLM over a loop-length KV cache (pass 1 + pass 2 of a 360p frame): eager with
    transformers' DynamicCache, eager with a StaticCache, and the StaticCache step captured as one CUDA graph
    (replayed per token; the argmax is the only host sync). Tokens of the three are compared."""
    import torch
    from transformers import DynamicCache, StaticCache

    from edgevr.backbones import load_backbone

    s = settings()
    dev = torch.device(s["device"])
    bb = load_backbone(s["model"], dtype=s["dtype"], device=s["device"])
    lm, tc = bb.lm, bb.text_config
    L0 = 64 if s["dry"] else 105 + 2 * 299 + 1  # the loop's prefix at 360p: text + two image spans
    n = s["graph_steps"]
    g = torch.Generator(device="cpu").manual_seed(0)
    x0 = (torch.randn(1, L0, tc.hidden_size, generator=g) * 0.02).to(dev, bb.model.dtype)
    embed = bb.model.get_input_embeddings()
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)

    def pos(start, length):
        p = torch.arange(start, start + length, device=dev)[None]
        return p[None].expand(3, 1, length) if bb.mrope else p

    def head(h):
        return bb.logits(h[:, -1]).float()

    out = dict(prefix_tokens=L0, steps=n, dtype=s["dtype"], device=str(dev))
    with torch.no_grad():
        # eager, DynamicCache (TorchBackend runs edgevr.runtime.KVCache: the same values, in preallocated buffers)
        res = lm(inputs_embeds=x0, position_ids=pos(0, L0), cache=DynamicCache(), use_cache=True)
        cache, tok = res.cache, head(res.last_hidden_state).argmax(-1)
        toks, sync_t = [], time.perf_counter()
        for i in range(n):
            res = lm(inputs_embeds=embed(tok[:, None]), position_ids=pos(L0 + i, 1), cache=cache, use_cache=True)
            cache, tok = res.cache, head(res.last_hidden_state).argmax(-1)
            toks.append(int(tok))
        sync()
        out["eager_dynamic_ms_per_token"] = (time.perf_counter() - sync_t) * 1e3 / n
        out["eager_dynamic_tokens"] = toks

        # StaticCache: fixed-size KV written in place at cache_position
        def static_cache():
            try:
                return StaticCache(config=tc, max_cache_len=L0 + n + 8)
            except TypeError:  # older signatures
                return StaticCache(config=tc, max_batch_size=1, max_cache_len=L0 + n + 8, device=dev,
                                   dtype=bb.model.dtype)

        def prefill_static():
            sc = static_cache()
            r = lm(inputs_embeds=x0, position_ids=pos(0, L0), cache=sc, use_cache=True,
                   cache_position=torch.arange(L0, device=dev))
            return sc, head(r.last_hidden_state).argmax(-1)

        try:
            sc, tok = prefill_static()
            toks, t = [], time.perf_counter()
            for i in range(n):
                cp = torch.tensor([L0 + i], device=dev)
                r = lm(inputs_embeds=embed(tok[:, None]), position_ids=pos(L0 + i, 1), cache=sc, use_cache=True,
                       cache_position=cp)
                tok = head(r.last_hidden_state).argmax(-1)
                toks.append(int(tok))
            sync()
            out["eager_static_ms_per_token"] = (time.perf_counter() - t) * 1e3 / n
            out["eager_static_tokens"] = toks
            out["static_equals_dynamic"] = toks == out["eager_dynamic_tokens"]
        except Exception as e:
            out["eager_static_error"] = f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
            return out

        # one decode step over static buffers, captured as a CUDA graph
        sc, tok = prefill_static()
        x_buf = embed(tok[:, None]).clone()
        p_buf = pos(L0, 1).clone()
        cp_buf = torch.tensor([L0], device=dev)

        def step():
            r = lm(inputs_embeds=x_buf, position_ids=p_buf, cache=sc, use_cache=True, cache_position=cp_buf)
            return head(r.last_hidden_state)

        if dev.type != "cuda":
            logits = step()  # the dry run exercises the step function; capture needs CUDA
            out["cuda_graph"] = "skipped: no CUDA device (dry run)"
            out["graph_step_logits_finite"] = bool(torch.isfinite(logits).all())
            return out
        try:
            side = torch.cuda.Stream()
            side.wait_stream(torch.cuda.current_stream())
            with torch.cuda.stream(side):
                for _ in range(2):  # warm-up writes position L0, which the first replay rewrites
                    step()
            torch.cuda.current_stream().wait_stream(side)
            graph = torch.cuda.CUDAGraph()
            with torch.cuda.graph(graph):
                logits_buf = step()
            toks, t = [], time.perf_counter()
            for i in range(n):
                graph.replay()
                tok = logits_buf.argmax(-1)
                toks.append(int(tok))  # the host sync the driver needs anyway
                x_buf.copy_(embed(tok[:, None]))
                p_buf.add_(1)
                cp_buf.add_(1)
            sync()
            out["cuda_graph_ms_per_token"] = (time.perf_counter() - t) * 1e3 / n
            out["cuda_graph_tokens"] = toks
            out["graph_equals_static"] = toks == out["eager_static_tokens"]
            out["cuda_graph"] = "captured"
        except Exception as e:
            out["cuda_graph"] = f"failed: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
        out["peak_gb"] = torch.cuda.max_memory_allocated() / 1e9
    return out


def merge(parts: list[Path]) -> dict:
    out = dict(check="edgevr gpu_check", dry_run=DRY, steps={})
    for p in parts:
        d = json.loads(p.read_text())
        out["steps"][d["step"]] = d
    env = out["steps"].get("env", {}).get("result", {})
    out["gpu"] = env.get("gpu") or ("none (dry run on CPU)" if DRY else None)
    out["nvidia_smi"] = env.get("nvidia_smi")
    out["missing"] = env.get("missing", []) + env.get("too_old", [])
    out["ok"] = {k: v.get("ok", False) for k, v in out["steps"].items()}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("step", choices=["env", "kernels", "bench", "graphs", "merge"])
    ap.add_argument("parts", nargs="*")
    ap.add_argument("--out", required=True)
    ap.add_argument("--tmp", default=None)
    args = ap.parse_args(argv)
    out = Path(args.out)
    if args.step == "merge":
        res = merge([Path(p) for p in args.parts if Path(p).exists()])
        out.write_text(json.dumps(res, indent=2, default=str) + "\n")
        print(json.dumps(dict(gpu=res["gpu"], ok=res["ok"], missing=res["missing"]), indent=1))
        return 0
    tmp = Path(args.tmp or out.parent)
    t = time.perf_counter()
    rec = dict(step=args.step)
    try:
        if args.step == "env":
            rec["result"] = step_env()
        elif args.step == "kernels":
            rec["result"] = step_kernels(tmp)
        elif args.step == "bench":
            rec["result"] = step_bench(tmp)
        else:
            rec["result"] = step_graphs()
        r = rec["result"]
        rec["ok"] = r.get("rc", 0) == 0 and not r.get("eager_static_error")
    except Exception as e:
        rec.update(ok=False, error=f"{type(e).__name__}: {e}", traceback=traceback.format_exc()[-4000:])
    rec["wall_s"] = time.perf_counter() - t
    out.write_text(json.dumps(rec, indent=2, default=str) + "\n")
    print(f"gpu_check {args.step}: {'ok' if rec['ok'] else 'FAILED'} in {rec['wall_s']:.1f} s"
          + ("" if rec["ok"] else f" ({rec.get('error') or (rec.get('result') or {}).get('tail', '')[-300:]})"))
    return 0 if rec["ok"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
