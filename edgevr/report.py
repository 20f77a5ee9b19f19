"""`edgevr ablate` (the paper's Table 2 rows and the baselines it tried, on one model) and `edgevr report`
(Tables 1-3 as markdown + JSON + a bar chart, from run directories and `edgevr bench --json` files).

Table 1: plain (baseline mode) vs loop (and adaptive, when run) per backbone and task, image first, no
ablation. When several runs fill one cell, the one with the most samples wins (ties: the later path).
Table 2: per model and task, the rows of ROWS that were run. Table 3: per bench file and mode, TFLOPs per
sample, samples/s, peak memory and latency.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

from edgevr.errors import EdgevrError


@dataclass(frozen=True)
class Row:
    key: str  # run directory name under `ablate --out`
    name: str
    mode: str
    order: str
    ablation: str | None
    group: str  # "baseline" (what the paper tried first) or "table2"


ROWS = [
    Row("plain-image_first", "plain, image first", "baseline", "image_first", None, "baseline"),
    Row("plain-prompt_first", "plain, prompt first (order swap)", "baseline", "prompt_first", None, "baseline"),
    Row("duplicate_image", "duplicated image", "loop", "image_first", "duplicate_image", "baseline"),
    Row("loop-image_first", "loop, image first", "loop", "image_first", None, "table2"),
    Row("loop-prompt_first", "loop, prompt first", "loop", "prompt_first", None, "table2"),
    Row("no_original", "loop, removing original", "loop", "image_first", "no_original", "table2"),
    Row("no_mlp", "loop, no MLP", "loop", "image_first", "no_mlp", "table2"),
]

# (summary key, column title, format) per task; the first is the task's headline metric.
TASK_METRICS = {
    "intentions": [("accuracy", "intentions accuracy", "{:.3f}")],
    "mementos": [("mean_judge_score", "mementos judge score (1-5)", "{:.2f}"),
                 ("mean_overlap", "mementos text overlap (ROUGE-L F1, not the paper's metric)", "{:.3f}")],
    "navigation": [("mean_final_distance", "navigation final distance (m, lower is better)", "{:.2f}")],
}
VARIANTS = {"baseline": "plain", "loop": "loop", "adaptive": "adaptive"}


def _row_of(s: dict) -> Row | None:
    for r in ROWS:
        if (r.mode, r.order, r.ablation) == (s.get("mode"), s.get("order"), s.get("ablation")):
            return r
    return None


def _fmt(value, fmt: str) -> str:
    return "n/a" if value is None else fmt.format(value)


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


# --- ablate ---------------------------------------------------------------------------------------------------
def run_ablation(cfg, rows=ROWS, no_mlp_reasoner: str | None = None, resume: bool = False,
                 progress: bool = True) -> list[dict]:
    """Every row on one model (loaded once) into cfg.out/<row.key>; writes ablation.md and ablation.json."""
    from edgevr.backbones import load_backbone
    from edgevr.evaluate import check_config, run_eval, torch_engine

    if cfg.backend != "torch":
        raise EdgevrError("ablate runs on the torch backend (an ONNX artifact has one layout built in)")
    no_mlp_reasoner = no_mlp_reasoner or cfg.reasoner
    if any(r.ablation == "no_mlp" for r in rows) and not no_mlp_reasoner.startswith(("random:", "init")):
        raise EdgevrError("the no-MLP row needs a reasoner trained without the gated MLP: pass --no-mlp-reasoner "
                          "DIR, or leave the row out with --rows")
    out = Path(cfg.out or f"runs/ablate/{cfg.task}-{Path(cfg.model).name}")
    check_config(replace(cfg, out=str(out)))
    bb = load_backbone(cfg.model, dtype=cfg.dtype, seed=cfg.seed, quant=cfg.quant)
    table = []
    for row in rows:
        rc = replace(cfg, mode=row.mode, order=row.order, ablation=row.ablation, out=str(out / row.key),
                     reasoner=no_mlp_reasoner if row.ablation == "no_mlp" else cfg.reasoner)
        s = run_eval(rc, resume=resume, engine=torch_engine(rc, bb), progress=progress)
        table.append({"row": row.key, "name": row.name, "group": row.group, "mode": row.mode, "order": row.order,
                      "ablation": row.ablation, "summary": s})
    metrics = TASK_METRICS[cfg.task]
    md = markdown_table(["row", "mode", "order", "ablation", "n"] + [m[1] for m in metrics],
                        [[t["name"], t["mode"], t["order"], t["ablation"] or "-", str(t["summary"]["n"])]
                         + [_fmt(t["summary"].get(k), f) for k, _, f in metrics] for t in table])
    title = f"# Ablations: {cfg.task} on {cfg.model}\n\n"
    (out / "ablation.md").write_text(title + md + "\n")
    (out / "ablation.json").write_text(json.dumps({"task": cfg.task, "model": cfg.model, "rows": table},
                                                  indent=2) + "\n")
    return out, table


def cmd_ablate(args) -> int:
    from edgevr.evaluate import config_from_args

    keys = [r.key for r in ROWS]
    rows = ROWS
    if args.rows:
        wanted = [k.strip() for k in args.rows.split(",") if k.strip()]
        unknown = [k for k in wanted if k not in keys]
        if unknown:
            raise EdgevrError(f"--rows: unknown row(s) {', '.join(unknown)}; rows are {', '.join(keys)}")
        rows = [r for r in ROWS if r.key in wanted]
    cfg = config_from_args(args, out=args.out or "")
    out, _ = run_ablation(cfg, rows, no_mlp_reasoner=args.no_mlp_reasoner, resume=args.resume)
    print((out / "ablation.md").read_text())
    return 0


# --- report ---------------------------------------------------------------------------------------------------
def find_runs(dirs) -> list[dict]:
    """Summaries of every run directory (holding summary.json) in or under dirs, with their path."""
    runs = []
    for d in dirs:
        d = Path(d)
        if not d.is_dir():
            raise EdgevrError(f"--runs {d}: no such directory")
        paths = sorted(d.rglob("summary.json"))
        if not paths:
            raise EdgevrError(f"--runs {d}: no summary.json in or under it (edgevr eval --out writes one)")
        for p in paths:
            try:
                s = json.loads(p.read_text())
            except ValueError:
                raise EdgevrError(f"{p}: not valid JSON") from None
            if not isinstance(s, dict) or s.get("task") not in TASK_METRICS:
                raise EdgevrError(f"{p}: not an edgevr eval summary (no known 'task')")
            runs.append(dict(s, path=str(p.parent)))
    return runs


def _best(runs: list[dict]) -> dict:
    return max(runs, key=lambda s: (s.get("n", 0), s["path"]))


def table1(runs: list[dict]) -> dict:
    cells: dict = {}
    for s in runs:
        if s.get("order") != "image_first" or s.get("ablation") or s.get("mode") not in VARIANTS:
            continue
        cells.setdefault((s["model"], VARIANTS[s["mode"]], s["task"]), []).append(s)
    tasks = [t for t in TASK_METRICS if any(k[2] == t for k in cells)]
    models = sorted({k[0] for k in cells})
    rows = []
    for m in models:
        for v in ("plain", "loop", "adaptive"):
            got = {t: _best(cells[(m, v, t)]) for t in tasks if (m, v, t) in cells}
            if got:
                rows.append({"model": m, "variant": v,
                             "metrics": {t: {k: got[t].get(k) for k, _, _ in TASK_METRICS[t]} | {"n": got[t]["n"]}
                                         for t in got}})
    return {"tasks": tasks, "rows": rows}


def table2(runs: list[dict]) -> list[dict]:
    groups: dict = {}
    for s in runs:
        row = _row_of(s)
        if row is not None:
            groups.setdefault((s["model"], s["task"]), {}).setdefault(row.key, []).append(s)
    out = []
    for (model, task), by_row in sorted(groups.items()):
        if not set(by_row) - {"plain-image_first", "loop-image_first"}:
            continue  # only Table 1's runs: no ablation to show
        rows = []
        for r in ROWS:
            if r.key in by_row:
                s = _best(by_row[r.key])
                rows.append({"row": r.key, "name": r.name, "group": r.group, "n": s["n"],
                             **{k: s.get(k) for k, _, _ in TASK_METRICS[task]}})
        out.append({"model": model, "task": task, "rows": rows})
    return out


BENCH_FIELDS = [("tflops_per_sample", "TFLOPs / sample", "{:.4g}"), ("samples_per_s", "samples/s", "{:.2f}"),
                ("peak_mem_mb", "peak memory (MB)", "{:.0f}"), ("latency_ms_p50", "latency p50 (ms)", "{:.1f}"),
                ("latency_ms_p90", "latency p90 (ms)", "{:.1f}")]


def table3(bench_paths) -> list[dict]:
    rows = []
    for p in bench_paths:
        try:
            b = json.loads(Path(p).read_text())
        except FileNotFoundError:
            raise EdgevrError(f"--bench {p}: file not found") from None
        except ValueError:
            raise EdgevrError(f"--bench {p}: not valid JSON") from None
        if not isinstance(b, dict) or not isinstance(b.get("modes"), dict) or not b["modes"]:
            raise EdgevrError(f"--bench {p}: expected an `edgevr bench --json` file with a 'modes' object")
        params = b.get("params") or {}
        for mode, m in b["modes"].items():
            rows.append({"model": b.get("model", Path(p).stem), "mode": mode, "bench": str(p),
                         "params_backbone": params.get("backbone"), "params_reasoner": params.get("reasoner"),
                         **{k: m.get(k) for k, _, _ in BENCH_FIELDS}})
    return rows


def render_markdown(t1: dict, t2: list[dict], t3: list[dict]) -> str:
    parts = ["# edgevr report"]
    if t1["rows"]:
        cols = [(t, k, title, f) for t in t1["tasks"] for k, title, f in TASK_METRICS[t]]
        parts += ["## Table 1: plain vs loop", markdown_table(
            ["model", "variant"] + [c[2] for c in cols],
            [[r["model"], r["variant"]] + [_fmt(r["metrics"].get(t, {}).get(k), f) for t, k, _, f in cols]
             for r in t1["rows"]])]
    for g in t2:
        metrics = TASK_METRICS[g["task"]]
        parts += [f"## Table 2: ablations, {g['task']} on {g['model']}", markdown_table(
            ["row", "n"] + [m[1] for m in metrics],
            [[r["name"], str(r["n"])] + [_fmt(r.get(k), f) for k, _, f in metrics] for r in g["rows"]])]
    if t3:
        parts += ["## Table 3: resources (edgevr bench)", markdown_table(
            ["model", "mode"] + [b[1] for b in BENCH_FIELDS],
            [[r["model"], r["mode"]] + [_fmt(r.get(k), f) for k, _, f in BENCH_FIELDS] for r in t3])]
    return "\n\n".join(parts) + "\n"


def render_chart(t1: dict, t2: list[dict], t3: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = []  # (title, labels, values)
    for t in t1["tasks"]:
        key, title, _ = TASK_METRICS[t][0]
        if t == "mementos" and all(r["metrics"].get(t, {}).get(key) is None for r in t1["rows"]):
            key, title, _ = TASK_METRICS[t][1]
        bars = [(f"{r['model']}\n{r['variant']}", r["metrics"][t].get(key)) for r in t1["rows"] if t in r["metrics"]]
        panels.append((f"Table 1: {title}", bars))
    for g in t2:
        key, title, _ = TASK_METRICS[g["task"]][0]
        if all(r.get(key) is None for r in g["rows"]):
            key, title, _ = TASK_METRICS[g["task"]][-1]
        panels.append((f"Table 2 ({g['model']}): {title}", [(r["name"], r.get(key)) for r in g["rows"]]))
    if t3:
        panels.append(("Table 3: samples/s", [(f"{r['model']}\n{r['mode']}", r.get("samples_per_s")) for r in t3]))
    if not panels:
        return
    fig, axes = plt.subplots(len(panels), 1, figsize=(9, 3.2 * len(panels)), squeeze=False)
    for ax, (title, bars) in zip(axes[:, 0], panels):
        labels = [b[0] for b in bars]
        values = [0.0 if b[1] is None else float(b[1]) for b in bars]
        drawn = ax.bar(range(len(bars)), values,
                       color=["#4c72b0" if "plain" in lab or "baseline" in lab else "#dd8452" for lab in labels])
        ax.bar_label(drawn, labels=["n/a" if b[1] is None else f"{float(b[1]):.3g}" for b in bars], fontsize=7)
        ax.set_xticks(range(len(bars)), labels, fontsize=7, rotation=20, ha="right")
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def build_report(run_dirs, bench_paths, out_dir) -> dict:
    if not run_dirs and not bench_paths:
        raise EdgevrError("report: pass --runs DIR... and/or --bench JSON...")
    runs = find_runs(run_dirs or [])
    t1, t2, t3 = table1(runs), table2(runs), table3(bench_paths or [])
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    report = {"table1": t1, "table2": t2, "table3": t3, "runs": [r["path"] for r in runs]}
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    (out / "report.md").write_text(render_markdown(t1, t2, t3))
    render_chart(t1, t2, t3, out / "report.png")
    return report


def cmd_report(args) -> int:
    build_report(args.runs, args.bench, args.out)
    print((Path(args.out) / "report.md").read_text())
    return 0


def add_parsers(subparsers, add_data_args) -> None:
    p = subparsers.add_parser("ablate", help="the paper's ablation rows (Table 2) on one model")
    add_data_args(p)
    p.add_argument("--rows", default=None, help="comma-separated subset of: " + ", ".join(r.key for r in ROWS))
    p.add_argument("--no-mlp-reasoner", default=None,
                   help="reasoner of the no-MLP row, trained without the gated MLP "
                        "(default: --reasoner if random:/init)")
    p.add_argument("--out", default=None, help="directory of the row runs and the table")
    p.set_defaults(func=cmd_ablate, mode="loop", json=None)

    p = subparsers.add_parser("report", help="Tables 1-3 from run directories and bench JSON")
    p.add_argument("--runs", nargs="*", default=[], help="run directories (searched recursively for summary.json)")
    p.add_argument("--bench", nargs="*", default=[], help="`edgevr bench --json` files")
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_report)
