"""`edgevr bench`: latency per stage, throughput, FLOPs and peak memory of each mode against the baseline,
from one run, as a llama-bench-style table, JSON and a stacked latency plot."""

from __future__ import annotations

import json
import platform
import statistics
import sys
import time
from dataclasses import asdict, dataclass, field

from edgevr.errors import EdgevrError

STAGES = ["preprocess", "vision", "pass1", "pass1_no_lora", "reasoner+reencode", "pass2", "decode", "generate"]
PROMPT = "Which person wants the robot's attention, and how are they asking for it?"


@dataclass
class BenchConfig:
    model: str = "small-qwen2.5-vl"
    modes: list = field(default_factory=lambda: ["baseline", "naive", "loop", "adaptive"])
    reasoner: str = "random:0"
    image_size: tuple = (640, 360)
    batch_size: int = 1
    dtype: str = "fp32"
    device: str = "cpu"
    warmup: int = 1
    reps: int = 5
    max_new_tokens: int = 8
    tau: float = 0.5
    backend: str = "torch"
    artifact: str | None = None


def frames(n: int, size: tuple, seed: int = 0):
    """Synthetic social-scene frames from the built-in generator (the images the trainer and eval use)."""
    from edgevr.synth import generate

    return [s.image for s in generate(n, seed=seed, size=size)]


# --- memory ----------------------------------------------------------------------------------------------
def reset_peak(device: str) -> None:
    if device == "cuda":
        import torch

        torch.cuda.reset_peak_memory_stats()
    else:
        try:  # Linux: writing 5 resets the peak RSS (VmHWM) of this process
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")
        except OSError:
            pass


def peak_mb(device: str) -> float:
    if device == "cuda":
        import torch

        return torch.cuda.max_memory_allocated() / 2**20
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


# --- FLOPs -----------------------------------------------------------------------------------------------
_SDPA_CPU_REGISTERED = False


def register_cpu_attention_flops() -> None:
    """torch counts sdpa's CUDA kernels but not its CPU flash kernel, so on CPU attention would be counted
    only where sdpa happens to take its math path (an explicit mask, say): count every call, densely."""
    global _SDPA_CPU_REGISTERED
    if _SDPA_CPU_REGISTERED:
        return
    import torch
    from torch.utils.flop_counter import register_flop_formula, sdpa_flop_count

    @register_flop_formula(torch.ops.aten._scaled_dot_product_flash_attention_for_cpu)
    def _sdpa_cpu(query, key, value, *args, out_shape=None, **kwargs) -> int:
        return sdpa_flop_count(query, key, value)  # shapes

    _SDPA_CPU_REGISTERED = True


def count_flops(engine, images, prompts, mode: str, tau: float, max_new_tokens: int) -> float:
    """FLOPs of one call, counted by torch's FlopCounterMode on the executed model (our fused op included)."""
    from torch.utils.flop_counter import FlopCounterMode

    register_cpu_attention_flops()
    with FlopCounterMode(display=False) as fc:
        engine.answer_batch(images, prompts, mode=mode, tau=tau, max_new_tokens=max_new_tokens)
    return float(fc.get_total_flops())


def reduced_preset(name: str, text_layers: int, vision_layers: int, full_vision: list[int]):
    """A shape-only preset cut to a few layers at full width, with a small vocabulary (lm_head rescaled)."""
    import copy

    from edgevr import presets

    p = copy.deepcopy(presets.PRESETS[name])
    p.name, p.shape_only = f"{name}-L{text_layers}V{vision_layers}", False
    p.text["num_hidden_layers"] = text_layers
    if "layer_types" in p.text:
        p.text["layer_types"] = p.text["layer_types"][:text_layers]
    key = "depth" if "depth" in p.vision else "num_hidden_layers"
    p.vision[key] = vision_layers
    if "fullatt_block_indexes" in p.vision:
        p.vision["fullatt_block_indexes"] = full_vision
    return p


def vision_kinds(name: str) -> tuple[int, int]:
    """(window-attention blocks, full-attention blocks) of a preset's vision tower."""
    from edgevr import presets

    v = presets.PRESETS[name].vision
    depth = v.get("depth", v.get("num_hidden_layers"))
    full = len(v.get("fullatt_block_indexes", [])) if "fullatt_block_indexes" in v else 0
    return depth - full, full


def flops_by_extrapolation(name: str, modes: list[str], image_size: tuple, max_new_tokens: int, tau: float,
                           reasoner: str = "random:0") -> dict:
    """Per-mode FLOPs at the public shapes without their weights: execute the loop on cut-down copies at full
    width (1-2 layers, small vocabulary), then extrapolate linearly per text layer and per vision-block kind,
    with lm_head rescaled to the real vocabulary. Checked against a full executed count in the tests."""
    import torch

    from edgevr import presets
    from edgevr.backbones import ADAPTERS
    from edgevr.reasoner import resolve_reasoner
    from edgevr.runtime import Engine

    register_cpu_attention_flops()
    full = presets.PRESETS[name]
    n_text = full.text["num_hidden_layers"]
    n_window, n_full = vision_kinds(name)
    has_full = "fullatt_block_indexes" in full.vision
    first_full = has_full and n_window == 0
    runs = {"base": (1, 1, [0] if first_full else []), "text": (2, 1, [0] if first_full else []),
            "win": (1, 2, [])}
    if has_full:
        runs["full"] = (1, 2, [1])
    imgs = frames(1, image_size)
    out = {m: {} for m in modes}
    vocab = full.text.get("vocab_size")
    for key, (t, v, fv) in runs.items():
        p = reduced_preset(name, t, v, fv)
        tok = presets.build_tokenizer(p.kind)
        cfg = presets.build_config(p, tok)
        cfg._attn_implementation = "sdpa"
        torch.manual_seed(0)
        model = presets._model_class(p.kind)(cfg).eval()
        presets._reinit_random(model, 0)
        model.generation_config.eos_token_id = None  # decode exactly max_new_tokens
        for q in model.parameters():
            q.requires_grad_(False)
        bb = ADAPTERS[p.kind](model, tok, presets.build_image_processor(p.kind, p.image), name=p.name)
        bb.eos_ids = set()
        eng = Engine(bb, resolve_reasoner(reasoner, bb))
        from torch.utils.flop_counter import FlopCounterMode

        for m in modes:
            with FlopCounterMode(display=False) as fc:
                eng.answer_batch(imgs, [PROMPT], mode=m, tau=tau, max_new_tokens=max_new_tokens)
            counts = fc.get_flop_counts()
            head = sum(sum(v.values()) for k, v in counts.items() if k.endswith("lm_head"))
            total = fc.get_total_flops()
            if vocab:
                total += head * (vocab / len(tok) - 1)
            out[m][key] = float(total)
        del eng, bb, model
    result = {}
    for m in modes:
        r = out[m]
        total = r["base"] + (n_text - 1) * (r["text"] - r["base"])
        win, fullb = r["win"] - r["base"], (r["full"] - r["base"]) if has_full else 0.0
        if first_full:  # the base run's one block is a full-attention block
            total += (n_full - 1) * fullb + n_window * win
        else:
            total += (n_window - 1) * win + n_full * fullb
        result[m] = total
    return result


# --- timing ----------------------------------------------------------------------------------------------
def _pct(xs, q):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q * (len(xs) - 1))))]


def time_mode(answer_batch, images, prompts, mode, cfg: BenchConfig) -> dict:
    from tqdm import tqdm

    for _ in range(cfg.warmup):
        answer_batch(images, prompts, mode=mode, tau=cfg.tau, max_new_tokens=cfg.max_new_tokens)
    reset_peak(cfg.device)
    lat, stages, ntok, skipped = [], [], [], []
    for _ in tqdm(range(cfg.reps), desc=f"bench {mode}", leave=False, file=sys.stderr):
        t = time.perf_counter()
        res = answer_batch(images, prompts, mode=mode, tau=cfg.tau, max_new_tokens=cfg.max_new_tokens)
        lat.append((time.perf_counter() - t) * 1e3)
        stages.append(res[0].timings_ms)
        ntok.append(statistics.mean(len(r.tokens) for r in res))
        skipped.append(statistics.mean(float(r.skipped_pass2) for r in res))
    keys = [k for k in STAGES if any(k in s for s in stages)]
    med = statistics.median(lat)
    out = dict(latency_ms_p50=med, latency_ms_p90=_pct(lat, 0.9), samples_per_s=len(images) * 1e3 / med,
               stages_ms={k: statistics.median(s.get(k, 0.0) for s in stages) for k in keys},
               peak_mem_mb=peak_mb(cfg.device), tokens=statistics.mean(ntok), reps_ms=lat,
               stages_reps_ms=stages)
    if out["stages_ms"].get("decode") and out["tokens"] > 1:
        out["decode_ms_per_token"] = out["stages_ms"]["decode"] / (out["tokens"] - 1)
    if mode == "adaptive":
        out["skipped_fraction"] = statistics.mean(skipped)
    return out


def hf_generate(eng, images, prompts, mode=None, tau=None, max_new_tokens=8):
    """transformers' own generate on the plain prompt (the baseline's reference), one sample at a time."""
    from edgevr.loop import prepare, run_naive

    out = []
    for im, p in zip(images, prompts):
        img, plan = prepare(eng.bb, im, p, eng.order, None, baseline=True)
        out.append(run_naive(eng.bb, None, img, plan, max_new_tokens))
    return out


def machine_info(device: str) -> dict:
    import os

    info = dict(platform=platform.platform(), processor=platform.processor() or platform.machine(),
                cpus=os.cpu_count(), python=platform.python_version())
    try:
        import torch

        info["torch"] = torch.__version__
        info["torch_threads"] = torch.get_num_threads()
        if device == "cuda":
            info["gpu"] = torch.cuda.get_device_name(0)
    except ImportError:
        pass
    return info


def run_bench(cfg: BenchConfig, command: str = "") -> dict:
    images = frames(cfg.batch_size, cfg.image_size)
    prompts = [PROMPT] * cfg.batch_size
    report = dict(model=cfg.model, backend=cfg.backend, config=asdict(cfg), command=command,
                  machine=machine_info(cfg.device), modes={})
    if cfg.backend == "onnx":
        from edgevr.deploy import DeployEngine

        if cfg.batch_size != 1:
            raise EdgevrError("--backend onnx benchmarks one sample at a time: use --batch-size 1")
        dep = DeployEngine(cfg.artifact)
        answer_batch = lambda ims, ps, **kw: [dep.answer(ims[0], ps[0], **kw)]  # noqa: E731
        report["params"] = getattr(dep, "params", {})
        for m in cfg.modes:
            if m == "naive":
                continue
            report["modes"][m] = time_mode(answer_batch, images, prompts, m, cfg)
    else:
        from edgevr.runtime import Engine

        eng = Engine.load(cfg.model, reasoner=cfg.reasoner, dtype=cfg.dtype, device=cfg.device)
        report["params"] = dict(backbone=sum(p.numel() for p in eng.bb.model.parameters()),
                                reasoner=sum(p.numel() for p in eng.reasoner.parameters()) if eng.reasoner else 0)
        for m in cfg.modes:
            r = time_mode(eng.answer_batch, images, prompts, m, cfg)
            r["tflops_per_sample"] = count_flops(eng, images, prompts, m, cfg.tau,
                                                 cfg.max_new_tokens) / 1e12 / cfg.batch_size
            report["modes"][m] = r
        if "baseline" in cfg.modes:  # the reference for "our baseline is not slower than transformers'"
            report["hf_generate"] = time_mode(lambda ims, ps, **kw: hf_generate(eng, ims, ps, **kw), images,
                                              prompts, "hf_generate", cfg)
    add_ratios(report)
    return report


def add_ratios(report: dict) -> None:
    base = report["modes"].get("baseline")
    if not base:
        return
    for r in report["modes"].values():
        r["latency_vs_baseline"] = r["latency_ms_p50"] / base["latency_ms_p50"]
        if r.get("tflops_per_sample") and base.get("tflops_per_sample"):
            r["flops_vs_baseline"] = r["tflops_per_sample"] / base["tflops_per_sample"]
    naive = report["modes"].get("naive")
    if naive:
        for r in report["modes"].values():
            r["latency_vs_naive"] = r["latency_ms_p50"] / naive["latency_ms_p50"]


def table(report: dict) -> str:
    rows = ["| mode | p50 ms | p90 ms | samples/s | TFLOPs/sample | x baseline (lat) | x baseline (FLOPs) | "
            "peak MB | " + " | ".join(STAGES) + " |",
            "|" + "---|" * (8 + len(STAGES))]
    for m, r in report["modes"].items():
        f = lambda k, fmt="{:.2f}": fmt.format(r[k]) if r.get(k) is not None else "-"  # noqa: E731
        st = " | ".join(f"{r.get('stages_ms', {}).get(k, 0):.1f}" if k in r.get("stages_ms", {}) else "-"
                        for k in STAGES)
        rows.append(f"| {m} | {f('latency_ms_p50', '{:.1f}')} | {f('latency_ms_p90', '{:.1f}')} | "
                    f"{f('samples_per_s')} | {f('tflops_per_sample', '{:.4f}')} | {f('latency_vs_baseline')} | "
                    f"{f('flops_vs_baseline')} | {f('peak_mem_mb', '{:.0f}')} | {st} |")
    hf = report.get("hf_generate")
    if hf:
        rows.append(f"\ntransformers generate (plain prompt, same model): p50 {hf['latency_ms_p50']:.1f} ms, "
                    f"p90 {hf['latency_ms_p90']:.1f} ms")
    return "\n".join(rows)


def plot(report: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    modes = list(report["modes"])
    fig, ax = plt.subplots(figsize=(7, 3.5))
    bottom = [0.0] * len(modes)
    for stage in STAGES:
        vals = [report["modes"][m].get("stages_ms", {}).get(stage, 0.0) for m in modes]
        if any(vals):
            ax.bar(modes, vals, bottom=bottom, label=stage)
            bottom = [b + v for b, v in zip(bottom, vals)]
    ax.set_ylabel("median latency per call (ms)")
    ax.set_title(f"edgevr bench: {report['model']} ({report['machine'].get('processor', '')})", fontsize=9)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _size(s: str) -> tuple:
    try:
        w, h = s.lower().split("x")
        return int(w), int(h)
    except ValueError:
        raise EdgevrError(f"--image-size {s!r}: expected WxH, e.g. 640x360") from None


def add_parser(sub) -> None:
    p = sub.add_parser("bench", help="latency, FLOPs and memory of each mode against the baseline")
    p.add_argument("--model", default="small-qwen2.5-vl")
    p.add_argument("--modes", default="baseline,naive,loop,adaptive")
    p.add_argument("--reasoner", default="random:0")
    p.add_argument("--image-size", default="640x360")
    p.add_argument("--batch-size", type=int, default=1)
    p.add_argument("--dtype", default="fp32", choices=["fp32", "bf16"])
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--max-new-tokens", type=int, default=8)
    p.add_argument("--tau", type=float, default=0.5)
    p.add_argument("--backend", default="torch", choices=["torch", "onnx"])
    p.add_argument("--artifact", default=None)
    p.add_argument("--json", default=None, help="write the report (with raw repetitions) here")
    p.add_argument("--plot", default=None, help="write a stacked latency-breakdown PNG here")
    p.add_argument("--flops-only", action="store_true",
                   help="count FLOPs and parameters only (works on the shape-only 7B/4B presets)")
    p.set_defaults(func=cmd_bench)


def cmd_bench(args) -> int:
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    bad = [m for m in modes if m not in ("baseline", "naive", "loop", "adaptive")]
    if bad:
        raise EdgevrError(f"unknown mode(s) {', '.join(bad)}")
    cfg = BenchConfig(model=args.model, modes=modes, reasoner=args.reasoner, image_size=_size(args.image_size),
                      batch_size=args.batch_size, dtype=args.dtype, device=args.device, warmup=args.warmup,
                      reps=args.reps, max_new_tokens=args.max_new_tokens, tau=args.tau, backend=args.backend,
                      artifact=args.artifact)
    command = args.command_line
    if args.flops_only:
        report = flops_report(cfg, command)
    else:
        report = run_bench(cfg, command)
    print(table(report) if not args.flops_only else flops_table(report))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2)
    if args.plot and not args.flops_only:
        plot(report, args.plot)
    return 0


def flops_report(cfg: BenchConfig, command: str) -> dict:
    from edgevr import presets
    from edgevr.backbones import ADAPTERS
    from edgevr.reasoner import ReasonerConfig, VisualReasoner

    if cfg.model not in presets.PRESETS:
        raise EdgevrError(f"--flops-only takes a preset ({', '.join(presets.PRESETS)})")
    import torch

    model, kind = presets.shape_only_model(cfg.model)
    tc, vc = model.config.get_text_config(), model.config.vision_config
    with torch.device("meta"):
        r = VisualReasoner(ReasonerConfig(kind, tc.hidden_size, vc.hidden_size, ADAPTERS[kind].slots))
    flops = flops_by_extrapolation(cfg.model, cfg.modes, cfg.image_size, cfg.max_new_tokens, cfg.tau,
                                   cfg.reasoner)
    report = dict(model=cfg.model, command=command, machine=machine_info("cpu"), config=asdict(cfg),
                  params=dict(backbone=sum(p.numel() for p in model.parameters()),
                              reasoner=sum(p.numel() for p in r.parameters())),
                  modes={m: dict(tflops_per_sample=f / 1e12) for m, f in flops.items()})
    base = report["modes"].get("baseline")
    for v in report["modes"].values():
        if base:
            v["flops_vs_baseline"] = v["tflops_per_sample"] / base["tflops_per_sample"]
    return report


def flops_table(report: dict) -> str:
    p = report["params"]
    rows = [f"params: backbone {p['backbone'] / 1e9:.3f} B, reasoner {p['reasoner'] / 1e6:.1f} M "
            f"({100 * p['reasoner'] / p['backbone']:.2f} %)", "", "| mode | TFLOPs/sample | x baseline |",
            "|---|---|---|"]
    for m, r in report["modes"].items():
        rows.append(f"| {m} | {r['tflops_per_sample']:.3f} | {r.get('flops_vs_baseline', float('nan')):.3f} |")
    return "\n".join(rows)
