"""`edgevr report`: Tables 1-3 as markdown + JSON + a bar chart, from run directories (their summary.json) and
`edgevr bench --json` files. Reads files only: nothing here runs a model.

Table 1: plain (baseline mode) vs loop (and adaptive, when run) per backbone and task, image first, no
ablation. When several runs fill one cell, the one with the most samples wins (ties: the later path).
Table 2: per model and task, the rows of ROWS that were run (the paper's ablations and the baselines it
tried; `edgevr ablate` runs them). Table 3: per bench file and mode, TFLOPs per sample, samples/s, peak memory
and latency.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from edgevr.cliargs import out_dir
from edgevr.constants import TASK_METRICS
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
COLUMNS = {
    "intentions": [(TASK_METRICS["intentions"], "intentions accuracy", "{:.3f}")],
    "mementos": [(TASK_METRICS["mementos"], "mementos judge score (1-5)", "{:.2f}"),
                 ("mean_overlap", "mementos text overlap (ROUGE-L F1, not the paper's metric)", "{:.3f}")],
    "navigation": [(TASK_METRICS["navigation"], "navigation final distance (m, lower is better)", "{:.2f}")],
}
VARIANTS = {"baseline": "plain", "loop": "loop", "adaptive": "adaptive"}


def _row_of(s: dict) -> Row | None:
    for r in ROWS:
        if (r.mode, r.order, r.ablation) == (s.get("mode"), s.get("order"), s.get("ablation")):
            return r
    return None


def fmt(value, pattern: str) -> str:
    return "n/a" if value is None else pattern.format(value)


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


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
            if not isinstance(s, dict) or s.get("task") not in COLUMNS:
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
    tasks = [t for t in COLUMNS if any(k[2] == t for k in cells)]
    models = sorted({k[0] for k in cells})
    rows = []
    for m in models:
        for v in ("plain", "loop", "adaptive"):
            got = {t: _best(cells[(m, v, t)]) for t in tasks if (m, v, t) in cells}
            if got:
                rows.append({"model": m, "variant": v,
                             "metrics": {t: {k: got[t].get(k) for k, _, _ in COLUMNS[t]} | {"n": got[t]["n"]}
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
                             **{k: s.get(k) for k, _, _ in COLUMNS[task]}})
        out.append({"model": model, "task": task, "rows": rows})
    return out


BENCH_FIELDS = [("tflops_per_sample", "TFLOPs / sample", "{:.4g}"), ("samples_per_s", "samples/s", "{:.2f}"),
                ("peak_mem_mb", "peak memory (MB)", "{:.0f}"), ("latency_ms_p50", "latency p50 (ms)", "{:.1f}"),
                ("latency_ms_p90", "latency p90 (ms)", "{:.1f}")]


def read_report(path, flag: str = "--compare") -> dict:
    """An `edgevr bench --json` report (a 'modes' object), or a one-line error naming the flag it came from."""
    try:
        r = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise EdgevrError(f"{flag} {path}: file not found") from None
    except ValueError:
        raise EdgevrError(f"{flag} {path}: not valid JSON") from None
    if not isinstance(r, dict) or not isinstance(r.get("modes"), dict) or not r["modes"]:
        raise EdgevrError(f"{flag} {path}: expected an `edgevr bench --json` report with a 'modes' object")
    return r


def table3(bench_paths) -> list[dict]:
    rows = []
    for p in bench_paths:
        b = read_report(p, "--bench")
        params = b.get("params") or {}
        for mode, m in b["modes"].items():
            rows.append({"model": b.get("model", Path(p).stem), "mode": mode, "bench": str(p),
                         "params_backbone": params.get("backbone"), "params_reasoner": params.get("reasoner"),
                         **{k: m.get(k) for k, _, _ in BENCH_FIELDS}})
    return rows


def render_markdown(t1: dict, t2: list[dict], t3: list[dict]) -> str:
    parts = ["# edgevr report"]
    if t1["rows"]:
        cols = [(t, k, title, f) for t in t1["tasks"] for k, title, f in COLUMNS[t]]
        parts += ["## Table 1: plain vs loop", markdown_table(
            ["model", "variant"] + [c[2] for c in cols],
            [[r["model"], r["variant"]] + [fmt(r["metrics"].get(t, {}).get(k), f) for t, k, _, f in cols]
             for r in t1["rows"]])]
    for g in t2:
        metrics = COLUMNS[g["task"]]
        parts += [f"## Table 2: ablations, {g['task']} on {g['model']}", markdown_table(
            ["row", "n"] + [m[1] for m in metrics],
            [[r["name"], str(r["n"])] + [fmt(r.get(k), f) for k, _, f in metrics] for r in g["rows"]])]
    if t3:
        parts += ["## Table 3: resources (edgevr bench)", markdown_table(
            ["model", "mode"] + [b[1] for b in BENCH_FIELDS],
            [[r["model"], r["mode"]] + [fmt(r.get(k), f) for k, _, f in BENCH_FIELDS] for r in t3])]
    return "\n\n".join(parts) + "\n"


def render_chart(t1: dict, t2: list[dict], t3: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = []  # (title, labels, values)
    for t in t1["tasks"]:
        key, title, _ = COLUMNS[t][0]
        if t == "mementos" and all(r["metrics"].get(t, {}).get(key) is None for r in t1["rows"]):
            key, title, _ = COLUMNS[t][1]
        bars = [(f"{r['model']}\n{r['variant']}", r["metrics"][t].get(key)) for r in t1["rows"] if t in r["metrics"]]
        panels.append((f"Table 1: {title}", bars))
    for g in t2:
        key, title, _ = COLUMNS[g["task"]][0]
        if all(r.get(key) is None for r in g["rows"]):
            key, title, _ = COLUMNS[g["task"]][-1]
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


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("report", help="Tables 1-3 from run directories and bench JSON")
    p.add_argument("--runs", nargs="*", default=[], help="run directories (searched recursively for summary.json)")
    p.add_argument("--bench", nargs="*", default=[], help="`edgevr bench --json` files")
    p.add_argument("--out", required=True, type=out_dir)
    p.set_defaults(func=cmd_report)
