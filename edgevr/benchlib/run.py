"""`edgevr bench` (timing): engines for the torch and onnx backends, the interleaved measurement, FLOPs on
the executed model, per-mode peak memory, noise readings and the report."""

from __future__ import annotations

import time
from dataclasses import asdict

from edgevr.benchlib import measure, memory, noise
from edgevr.benchlib import trace as tracing
from edgevr.benchlib.common import PAPER_TABLE3, PROMPT, SCHEMA, SCHEMA_VERSION, engine_mode, samples
from edgevr.benchlib.env import fingerprint, machine_info, process_age_s, software
from edgevr.errors import EdgevrError


def hf_generate(eng, images, prompts, mode=None, tau=None, max_new_tokens=8):
    """transformers' own generate on the plain prompt (the baseline's reference), one sample at a time."""
    from edgevr.loop import prepare, run_naive

    out = []
    for im, p in zip(images, prompts):
        img, plan = prepare(eng.bb, im, p, eng.order, None, baseline=True)
        out.append(run_naive(eng.bb, None, img, plan, max_new_tokens))
    return out


def make_runners(cfg, modes: list[str]):
    """{mode: zero-argument call} for the configured backend, and (engine, params)."""
    from edgevr.engine import EngineSpec, open_engine

    images = samples(cfg.batch_size, cfg.images, cfg.image_size)
    prompts = [PROMPT] * cfg.batch_size
    kw = dict(tau=cfg.tau, max_new_tokens=cfg.max_new_tokens)
    eng = open_engine(EngineSpec(backend=cfg.backend, artifact=cfg.artifact, model=cfg.model, reasoner=cfg.reasoner,
                                 dtype=cfg.dtype, device=cfg.device, threads=cfg.threads,
                                 pass2_layout=cfg.pass2_layout, decode=cfg.decode))
    if eng.batch_rows is not None and cfg.batch_size > eng.batch_rows:
        raise EdgevrError(f"--backend {cfg.backend} benchmarks {eng.batch_rows} sample(s) at a time: use "
                          f"--batch-size {eng.batch_rows}")
    schema = None
    if cfg.json_schema:
        from edgevr.constraint import schema_file

        schema = schema_file(cfg.json_schema)
    runners = {m: (lambda m=m: eng.answer_batch(images, prompts, mode=engine_mode(m), **kw,
                                                constraint=None if m == engine_mode(m) else schema))
               for m in modes if engine_mode(m) in eng.modes}
    if "hf_generate" in modes:
        runners["hf_generate"] = lambda: hf_generate(eng, images, prompts, max_new_tokens=cfg.max_new_tokens)
    d = eng.describe()
    return runners, dict(engine=eng, params=d["params"], notes=d["notes"], images=images, prompts=prompts)


def run_bench(cfg, command: str = "", trace_path: str | None = None, progress: bool = True) -> dict:
    threads = None
    if cfg.threads and cfg.backend == "torch":
        import torch

        threads = torch.get_num_threads()
    try:
        return _run_bench(cfg, command, trace_path, progress)
    finally:
        if threads:  # --threads is this run's setting, not the caller's process's
            torch.set_num_threads(threads)


def _run_bench(cfg, command: str, trace_path: str | None, progress: bool) -> dict:
    import sys

    from edgevr.hw import bf16_note

    t_start = time.perf_counter()
    note = bf16_note(cfg.device, cfg.dtype) if cfg.backend == "torch" else None
    if note:
        print(f"edgevr bench: {note}", file=sys.stderr)
    modes = list(cfg.modes)
    if cfg.backend == "torch" and cfg.hf_generate and "baseline" in modes:
        modes.append("hf_generate")  # transformers' generate on the same plain prompt, interleaved too
    if cfg.json_schema:
        modes += [m + SCHEMA for m in cfg.modes]
    cuda = cfg.device == "cuda" and cfg.backend == "torch"
    how = cfg.memory if cfg.memory != "auto" else ("cuda" if cuda else "subprocess")
    # nothing is timed until the rounds: the memory children load and run beside this process's loading (and the
    # FLOP count), and the rounds get what the budget leaves
    collect = memory.start_peaks(cfg, [m for m in modes if m != "hf_generate"]) if how == "subprocess" else None
    runners, info = make_runners(cfg, modes)
    modes = list(runners)  # those the backend has
    measured = [m for m in modes if m != "hf_generate"]
    t_loaded = time.perf_counter()
    flops = count_mode_flops(cfg, info, measured)
    t_flops = time.perf_counter()
    peaks = collect() if collect else {}
    t_memory = time.perf_counter()
    before = noise.sample(cfg.noise_window_s)  # after loading: our own start-up is not the machine's load
    sync = None
    cuda_peaks: dict = {}
    before_rep = after_rep = None
    if cuda:
        import torch

        sync = torch.cuda.synchronize

        def before_rep(mode):
            torch.cuda.reset_peak_memory_stats()

        def after_rep(mode, rep):
            cuda_peaks[mode] = max(cuda_peaks.get(mode, 0.0), torch.cuda.max_memory_allocated() / 2**20)

    left = cfg.max_seconds - (time.perf_counter() - t_start) - cfg.noise_window_s  # for warm-up and rounds
    window = noise.CpuWindow().start()
    run = measure.interleave(runners, warmup=cfg.warmup, reps=cfg.reps, min_rounds=cfg.min_rounds,
                             max_rounds=cfg.max_rounds, target=cfg.target, max_seconds=max(left, 0.0),
                             reference=cfg.reference, sync=sync, progress=progress, before_rep=before_rep,
                             after_rep=after_rep)
    during = window.stop()
    after = noise.sample(cfg.noise_window_s)
    pairs = measure.ratio_pairs(modes, cfg.reference) + [(m, engine_mode(m)) for m in modes if m != engine_mode(m)]
    ratios = measure.ratios(run["reps"], pairs)
    verdict = noise.assess(before, during, after, ratios, target=cfg.target, own_load=collect is not None)
    report = dict(schema_version=SCHEMA_VERSION, kind="latency", model=cfg.model, backend=cfg.backend,
                  config=asdict(cfg), command=command, machine=machine_info(cfg.device),
                  fingerprint=fingerprint(cfg.device), software=software(), params=info["params"],
                  measurement=dict(interleaved=True, rounds=run["rounds"], warmup_per_mode=cfg.warmup,
                                   stopped_by=run["stopped_by"], seconds=run["seconds"], order=modes,
                                   reference=cfg.reference if cfg.reference in modes else modes[0],
                                   interval="95 % percentile bootstrap over rounds of the median per-round ratio"),
                  noise=dict(verdict, before=before, during=during, after=after), ratios=ratios, modes={},
                  notes=([note] if note else []) + info["notes"])
    for m in modes:
        s = measure.mode_summary(run["reps"][m], cfg.batch_size)
        if m == "hf_generate":
            report["hf_generate"] = s
        else:
            report["modes"][m] = s
    for key, r in ratios.items():  # per-mode shortcuts, as in the first version of the schema
        m, against = key.split("/")
        target = report["hf_generate"] if m == "hf_generate" else report["modes"].get(m)
        if target is not None and against in ("baseline", "naive"):
            target[f"latency_vs_{against}"] = r["median"]
            target[f"latency_vs_{against}_ci"] = r["ci"]
    if "baseline" in report["modes"]:
        report["modes"]["baseline"]["latency_vs_baseline"] = 1.0
        report["modes"]["baseline"]["latency_vs_baseline_ci"] = [1.0, 1.0]
    if "naive" in report["modes"]:
        report["modes"]["naive"]["latency_vs_naive"] = 1.0
    for m, tf in flops.items():
        report["modes"][m]["tflops_per_sample"] = tf
    base = report["modes"].get("baseline")
    for r in report["modes"].values():
        if base and r.get("tflops_per_sample") and base.get("tflops_per_sample"):
            r["flops_vs_baseline"] = r["tflops_per_sample"] / base["tflops_per_sample"]
    mem_modes = list(report["modes"])
    if how == "cuda" or (cuda and how != "off"):
        for m in mem_modes:
            report["modes"][m].update(peak_mem_mb=cuda_peaks.get(m),
                                      peak_mem_method="torch.cuda.max_memory_allocated, reset per repetition")
    elif how == "subprocess":
        for m in mem_modes:
            p = peaks[m]
            report["modes"][m].update(peak_mem_mb=p.get("peak_rss_mb"), loaded_rss_mb=p.get("loaded_rss_mb"),
                                      peak_mem_method="peak RSS of a fresh process per mode", **(
                                          {"peak_mem_error": p["error"]} if "error" in p else {}))
    elif how == "inprocess":  # cheap and biased: the allocator keeps what earlier modes freed
        for m in mem_modes:
            memory.reset_hwm()
            runners[m]()
            report["modes"][m].update(peak_mem_mb=memory.peak_rss_mb(),
                                      peak_mem_method="peak RSS in-process (biased by earlier modes)")
    hit = [m for m, r in report["modes"].items() if r.get("frame_cache_hits")]
    if hit:
        report["noise"]["notes"].append(f"the frame cache served repetitions of {', '.join(hit)}: those are "
                                        f"cache-hit timings")
    report["paper_table3"] = paper_comparison(report)
    if cfg.json_schema:
        report["constraint"] = constraint_cost(report)
    report["seconds"] = time.perf_counter() - t_start
    report["wall_s"] = dict(run=report["seconds"], process_age=process_age_s(), budget=cfg.max_seconds,
                            load=t_loaded - t_start, flops=t_flops - t_loaded, memory_wait=t_memory - t_flops,
                            rounds_budget=max(left, 0.0))
    if trace_path:
        tracing.write(trace_path, tracing.events(run["reps"], run["t0_ms"], run["warmup"], meta=dict(
            model=cfg.model, backend=cfg.backend, device=cfg.device, command=command)))
        report["trace"] = trace_path
    return report


def count_mode_flops(cfg, info: dict, modes: list[str]) -> dict:
    """{mode: executed TFLOPs per sample} (torch; {} otherwise or without cfg.flops). Counted before the rounds,
    so the rounds know what the budget leaves."""
    if not (cfg.flops and cfg.backend == "torch"):
        return {}
    from edgevr.benchlib.flops import count_flops

    return {m: count_flops(info["engine"], info["images"], info["prompts"], m, cfg.tau, cfg.max_new_tokens)
            / 1e12 / cfg.batch_size
            for m in modes if m == engine_mode(m)}  # a constrained mode: a mask, not FLOPs


def constraint_cost(report: dict) -> dict:
    """Per constrained mode: the mask's milliseconds per token (computing the mask, applying it, advancing the
    matcher) against one decode step, and the whole answer's latency against the same mode free."""
    out = {}
    for m, r in report["modes"].items():
        free = report["modes"].get(engine_mode(m))
        if m == engine_mode(m) or free is None or not r.get("tokens"):
            continue
        per_token = r["stages_ms"].get("constraint", 0.0) / r["tokens"]
        step = r.get("decode_ms_per_token")
        lat = report["ratios"].get(f"{m}/{engine_mode(m)}") or {}
        out[m] = dict(constraint_ms_per_token=per_token, decode_ms_per_step=step,
                      cost_vs_decode_step=per_token / step if step else None, tokens=r["tokens"],
                      free_tokens=free.get("tokens"), latency_vs_free=lat.get("median"), latency_vs_free_ci=lat.get("ci"))
    return out


def paper_comparison(report: dict) -> dict:
    """Ours beside the paper's Table 3 (RTX 3090, Qwen2.5-VL-7B): absolute numbers differ by hardware and
    model, so the comparable figures are the loop/baseline ratios."""
    out = dict(PAPER_TABLE3)
    p = PAPER_TABLE3
    out["paper_ratios"] = dict(throughput=p["loop"]["samples_per_s"] / p["baseline"]["samples_per_s"],
                               memory=p["loop"]["memory_gb"] / p["baseline"]["memory_gb"])
    b, lp = report["modes"].get("baseline"), report["modes"].get("loop")
    if b and lp:
        r = report["ratios"].get("loop/baseline")
        ours = dict(baseline=dict(samples_per_s=b["samples_per_s"], memory_gb=(b.get("peak_mem_mb") or 0) / 1024),
                    loop=dict(samples_per_s=lp["samples_per_s"], memory_gb=(lp.get("peak_mem_mb") or 0) / 1024))
        ours["ratios"] = dict(throughput=1 / r["median"] if r else None,
                              throughput_ci=[1 / r["ci"][1], 1 / r["ci"][0]] if r else None,
                              memory=(lp["peak_mem_mb"] / b["peak_mem_mb"]) if lp.get("peak_mem_mb") and
                              b.get("peak_mem_mb") else None)
        out["ours"] = ours
    return out
