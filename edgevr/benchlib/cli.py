"""`edgevr bench` command line: the table, the plot, and the --compare / --flops-only entry points."""

from __future__ import annotations

import json

from edgevr.benchlib.common import STAGES, BenchConfig
from edgevr.cliargs import (NONNEG, NONNEG_INT, POSITIVE, POSITIVE_INT, TOKENS, UNIT, Range, add_decode, out_file,
                            size_text)
from edgevr.constants import BACKENDS, DTYPES, MODES, PASS2_LAYOUTS
from edgevr.errors import EdgevrError


def _ci(r: dict, key: str) -> str:
    v, ci = r.get(key), r.get(key + "_ci")
    if v is None:
        return "-"
    return f"{v:.2f} [{ci[0]:.2f}, {ci[1]:.2f}]" if ci else f"{v:.2f}"


def table(report: dict) -> str:
    warn = (report.get("noise") or {}).get("warning")
    rows = [warn] if warn else []
    rows += ["| mode | p50 ms | p90 ms | samples/s | x baseline (lat, 95% CI) | x naive (lat, 95% CI) | "
             "TFLOPs/sample | x baseline (FLOPs) | peak MB | " + " | ".join(STAGES) + " |",
             "|" + "---|" * (9 + len(STAGES))]
    for m, r in report["modes"].items():
        f = lambda k, fmt="{:.2f}": fmt.format(r[k]) if r.get(k) is not None else "-"  # noqa: E731
        st = " | ".join(f"{r['stages_ms'][k]:.1f}" if k in r.get("stages_ms", {}) else "-" for k in STAGES)
        rows.append(f"| {m} | {f('latency_ms_p50', '{:.1f}')} | {f('latency_ms_p90', '{:.1f}')} | "
                    f"{f('samples_per_s')} | {_ci(r, 'latency_vs_baseline')} | {_ci(r, 'latency_vs_naive')} | "
                    f"{f('tflops_per_sample', '{:.4f}')} | {f('flops_vs_baseline')} | {f('peak_mem_mb', '{:.0f}')} | "
                    f"{st} |")
    ms = report.get("measurement") or {}
    if ms:
        rows.append(f"\n{ms['rounds']} interleaved rounds after {ms['warmup_per_mode']} warm-up call(s) per mode, "
                    f"stopped by {ms['stopped_by']} after {ms['seconds']:.0f} s; per-round ratios, median "
                    f"[95 % bootstrap interval]:")
        for k, r in (report.get("ratios") or {}).items():
            rows.append(f"  {k}: {r['median']:.3f} [{r['ci'][0]:.3f}, {r['ci'][1]:.3f}] "
                        f"(+-{100 * r['rel_halfwidth']:.1f} %)")
    for m, c in (report.get("constraint") or {}).items():
        lat = c["latency_vs_free"]
        rows.append(f"constraint ({m}): {c['constraint_ms_per_token']:.3f} ms per token = "
                    + (f"{100 * c['cost_vs_decode_step']:.1f} % of a decode step ({c['decode_ms_per_step']:.2f} ms)"
                       if c["cost_vs_decode_step"] is not None else "(no decode step to compare with)")
                    + f"; answer latency vs free {lat:.3f}" * (lat is not None)
                    + f" ({c['tokens']:.0f} vs {c['free_tokens']:.0f} tokens)")
    hf = report.get("hf_generate")
    if hf:
        rows.append(f"transformers generate (plain prompt, same model, interleaved): p50 "
                    f"{hf['latency_ms_p50']:.1f} ms; our baseline / generate "
                    + (f"{1 / hf['latency_vs_baseline']:.3f}" if hf.get("latency_vs_baseline") else "-"))
    nz = report.get("noise")
    if nz:
        b, d = nz.get("before") or {}, nz.get("during") or {}
        load = (b.get("loadavg") or [None])[0]
        rows.append(f"noise: load {load if load is None else round(load, 2)} on {b.get('usable_cpus')} cores before, "
                    f"other processes {d.get('other_cores', float('nan')):.2f} cores during the run; "
                    f"{'CONTENDED' if nz['contended'] else 'quiet'}"
                    + ("; " + "; ".join(nz["notes"]) if nz.get("notes") else ""))
    p = report.get("paper_table3")
    if p and p.get("ours"):
        o, pr = p["ours"], p["paper_ratios"]
        thr = o["ratios"]["throughput"]
        ci = o["ratios"].get("throughput_ci")
        mem = o["ratios"].get("memory")
        rows.append(f"paper Table 3 ({p['model']}, {p['gpu']}): samples/s {p['baseline']['samples_per_s']} -> "
                    f"{p['loop']['samples_per_s']} (loop/baseline {pr['throughput']:.3f}), memory "
                    f"{p['baseline']['memory_gb']} -> {p['loop']['memory_gb']} GB ({pr['memory']:.3f}); ours "
                    f"({report['model']}): samples/s {o['baseline']['samples_per_s']:.2f} -> "
                    f"{o['loop']['samples_per_s']:.2f} "
                    f"(loop/baseline {thr:.3f} [{ci[0]:.3f}, {ci[1]:.3f}]), peak memory "
                    f"{o['baseline']['memory_gb']:.2f} -> {o['loop']['memory_gb']:.2f} GB"
                    + (f" ({mem:.3f})" if mem else ""))
    line = precision_line(report)
    if line:
        rows.append(line)
    return "\n".join(rows)


def precision_line(report: dict) -> str:
    """How precise the run was, and how to make it more so: the widest ratio interval against the target."""
    ms, cfg, ratios = report.get("measurement") or {}, report.get("config") or {}, report.get("ratios") or {}
    if not ms or not ratios:
        return ""
    k, r = max(ratios.items(), key=lambda kv: kv[1]["rel_halfwidth"])
    wall = report.get("wall_s") or {}
    head = f"precision: every ratio within +-{100 * r['rel_halfwidth']:.1f} % (the widest, {k}), 95 % interval over " \
           f"{ms['rounds']} rounds; target +-{100 * cfg.get('target', 0):.0f} %"
    if ms["rounds"] < 3:
        head = f"precision: {ms['rounds']} round(s), no interval yet"
    more = "" if ms["stopped_by"] == "precision" else (
        f"; stopped by {ms['stopped_by']}: --max-seconds {4 * cfg.get('max_seconds', 60):.0f} narrows it")
    return head + more + (f"; the run took {wall['run']:.0f} s ({wall['process_age']:.0f} s since the process "
                          f"started)" if wall else "")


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
    err = [[report["modes"][m]["latency_ms_p50"] - report["modes"][m]["latency_ms_ci"][0] for m in modes],
           [report["modes"][m]["latency_ms_ci"][1] - report["modes"][m]["latency_ms_p50"] for m in modes]]
    ax.errorbar(modes, [report["modes"][m]["latency_ms_p50"] for m in modes], yerr=err, fmt="none", ecolor="k",
                capsize=3, label="p50, 95% CI")
    title = f"edgevr bench: {report['model']} ({report['machine'].get('processor', '')})"
    if (report.get("noise") or {}).get("contended"):
        title += " - CONTENDED"
    ax.set_ylabel("median latency per call (ms)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _size(s: str) -> tuple:
    from edgevr.cliargs import parse_size

    try:
        return parse_size(s)
    except EdgevrError as e:
        raise EdgevrError(f"--image-size: {e}") from None


def _reps_text(s: str) -> str:
    """--reps as argparse checks it: auto or a positive round count."""
    if s != "auto":
        POSITIVE_INT(s)
    return s


def _reps(s: str):
    if s == "auto":
        return None
    try:
        n = int(s)
    except ValueError:
        raise EdgevrError(f"--reps {s!r}: expected a number of rounds or auto") from None
    if n < 1:
        raise EdgevrError("--reps must be at least 1")
    return n


def add_parser(sub) -> None:
    p = sub.add_parser("bench", help="latency, FLOPs and memory of each mode against the baseline",
                       description="Interleaved rounds (A B C A B C ...) after a warm-up per mode; per-round "
                                   "ratios as median and 95% bootstrap interval; noise readings and a contention "
                                   "warning; per-mode peak memory; traces; comparisons of two runs.")
    p.add_argument("--model", default="small-qwen2.5-vl")
    p.add_argument("--modes", default="baseline,loop",
                   help="the modes timed (default: the loop against the plain model, the first command's question); "
                        "baseline,naive,loop,adaptive for the whole comparison")
    p.add_argument("--reasoner", default="random:0")
    p.add_argument("--image-size", default="640x360", type=size_text)
    p.add_argument("--batch-size", type=Range(int, 1, 1024), default=1)
    p.add_argument("--images", type=Range(int, 1, 64), default=1, help="images per prompt (frames of one scene, in order)")
    p.add_argument("--pass2-layout", default=None, choices=PASS2_LAYOUTS,
                   help="pass 2's layout (default: user_turn; an artifact's own for --backend onnx)")
    p.add_argument("--dtype", default="fp32", choices=DTYPES)
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--warmup", type=NONNEG_INT, default=1, help="warm-up calls per mode before the rounds")
    p.add_argument("--reps", default="auto", type=_reps_text,
                   help="interleaved rounds; auto (default): until every ratio against --reference is known to "
                        "+-target (95%% interval), between --min-rounds and --max-rounds")
    p.add_argument("--min-rounds", type=POSITIVE_INT, default=8)
    p.add_argument("--max-rounds", type=POSITIVE_INT, default=40)
    p.add_argument("--target", type=POSITIVE, default=10.0, help="auto rounds: interval half-width goal, percent")
    p.add_argument("--max-seconds", type=POSITIVE, default=60.0,
                   help="the run's budget (after Python's imports): loading, the FLOP count and the per-mode "
                        "memory processes (before the rounds, side by side), then warm-up and rounds: no round "
                        "is started that would end after it")
    p.add_argument("--threads", type=Range(int, 0, 4096), default=0,
                   help="torch / onnxruntime intra-op threads (0: the library default); on a contended box "
                        "fewer threads than cores avoids spinning against other processes")
    p.add_argument("--reference", default=None,
                   help="the mode every ratio is taken against (default: baseline when run, else the first mode)")
    p.add_argument("--max-new-tokens", type=TOKENS, default=8)
    p.add_argument("--json-schema", default=None, metavar="FILE",
                   help="also run every mode constrained to this JSON schema (mode+schema, interleaved) and report "
                        "the constraint's cost per token against a decode step")
    p.add_argument("--tau", type=UNIT, default=0.5)
    add_decode(p)
    p.add_argument("--backend", default="torch", choices=BACKENDS)
    p.add_argument("--artifact", default=None)
    p.add_argument("--memory", default="auto", choices=["auto", "subprocess", "inprocess", "off"],
                   help="peak memory per mode: auto = a fresh process per mode on CPU, allocator peak reset per "
                        "mode on CUDA; inprocess is cheap but biased by earlier modes")
    p.add_argument("--flops", action="store_true",
                   help="also count each mode's executed FLOPs (one call per mode under torch's FLOP counter: "
                        "slower than the call itself; --flops-only counts them alone, on any preset's shapes)")
    p.add_argument("--no-flops", action="store_true", help="(the default) no FLOP count")
    p.add_argument("--hf-generate", action="store_true",
                   help="also time transformers' own generate on the plain prompt (the baseline's reference row)")
    p.add_argument("--no-hf-generate", action="store_true", help="(the default) no transformers-generate row")
    p.add_argument("--noise-window", type=NONNEG, default=1.0,
                   help="seconds of other processes' CPU share sampled before and after the run")
    p.add_argument("--json", default=None, type=out_file, help="write the report (with raw repetitions) here")
    p.add_argument("--plot", default=None, type=out_file, help="write a stacked latency-breakdown PNG here")
    p.add_argument("--trace", default=None, type=out_file, help="write Chrome trace-event JSON here (Perfetto, chrome://tracing)")
    p.add_argument("--flops-only", action="store_true",
                   help="count FLOPs and parameters only (works on the shape-only 7B/4B presets)")
    p.add_argument("--compare", nargs=2, metavar=("A.json", "B.json"), default=None,
                   help="compare two --json reports (B against A) instead of running")
    p.add_argument("--fail-on-regression", type=NONNEG, default=None, metavar="PCT",
                   help="with --compare: exit 1 when a mode's total is slower by more than PCT percent "
                        "(interval above 0)")
    p.add_argument("--allow-cross-machine", action="store_true",
                   help="with --compare: compare runs from different machines anyway (flagged on every line)")
    p.set_defaults(func=cmd_bench)


def cmd_compare(args) -> int:
    from edgevr.benchlib import compare as cmp

    a, b = cmp.load(args.compare[0]), cmp.load(args.compare[1])
    thr = args.fail_on_regression if args.fail_on_regression is not None else 5.0
    c = cmp.compare(a, b, threshold_pct=thr, allow_cross_machine=args.allow_cross_machine)
    print(cmp.render(c, args.compare[0], args.compare[1]))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(c, f, indent=2)
    return 1 if args.fail_on_regression is not None and c["regressions"] else 0


def cmd_bench(args) -> int:
    if args.compare:
        return cmd_compare(args)
    if args.fail_on_regression is not None:
        raise EdgevrError("--fail-on-regression goes with --compare A.json B.json")
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    bad = [m for m in modes if m not in MODES]
    if bad or not modes:
        raise EdgevrError(f"unknown mode(s) {', '.join(bad) or '(none given)'}; use {', '.join(MODES)}")
    if args.reference is not None and args.reference not in modes:
        raise EdgevrError(f"--reference {args.reference} is not among --modes {','.join(modes)}")
    reference = args.reference or ("baseline" if "baseline" in modes else modes[0])
    if args.warmup < 0 or args.min_rounds < 1 or args.max_rounds < args.min_rounds or args.max_seconds <= 0:
        raise EdgevrError("--warmup >= 0, 1 <= --min-rounds <= --max-rounds and --max-seconds > 0, please")
    if args.images < 1 or args.batch_size < 1:
        raise EdgevrError("--images and --batch-size must be >= 1")
    if args.json_schema:
        from edgevr.constraint import schema_file

        schema_file(args.json_schema)  # a bad schema is one line before anything loads
        if args.flops_only:
            raise EdgevrError("--json-schema times constrained decoding: it does not go with --flops-only")
    cfg = BenchConfig(model=args.model, modes=modes, reasoner=args.reasoner, image_size=_size(args.image_size),
                      images=args.images,
                      batch_size=args.batch_size, dtype=args.dtype, device=args.device, warmup=args.warmup,
                      reps=_reps(args.reps), min_rounds=args.min_rounds, max_rounds=args.max_rounds,
                      target=args.target / 100, max_seconds=args.max_seconds, reference=reference,
                      max_new_tokens=args.max_new_tokens, tau=args.tau, backend=args.backend, artifact=args.artifact,
                      memory=args.memory, noise_window_s=args.noise_window, threads=args.threads,
                      flops=args.flops and not args.no_flops, pass2_layout=args.pass2_layout,
                      hf_generate=args.hf_generate and not args.no_hf_generate, json_schema=args.json_schema,
                      decode=args.decode)
    command = getattr(args, "command_line", "edgevr bench")
    if args.flops_only:
        from edgevr.benchlib import flops

        report = flops.flops_report(cfg, command)
        print(flops.flops_table(report))
    else:
        from edgevr.benchlib.run import run_bench

        report = run_bench(cfg, command, trace_path=args.trace)
        print(table(report))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2)
    if args.plot and not args.flops_only:
        plot(report, args.plot)
    return 0
