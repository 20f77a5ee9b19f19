"""`edgevr bench --compare A.json B.json`: per mode and stage, how B differs from A (relative change of the
median, with a 95 % bootstrap interval from both runs' repetitions), the per-round ratios (loop/baseline...)
of both, and regressions: B slower than A by more than PCT with the interval above zero. Runs from different
machines (hardware fingerprints) are refused unless --allow-cross-machine, and then flagged on every line."""

from __future__ import annotations

import json
from pathlib import Path

from edgevr.benchlib import stats
from edgevr.benchlib.common import SCHEMA_VERSION, STAGES
from edgevr.errors import EdgevrError
from edgevr.report import read_report


def load(path: str) -> dict:
    r = read_report(path)
    v = r.get("schema_version", 1)
    if v > SCHEMA_VERSION:
        raise EdgevrError(f"--compare {path}: schema version {v} is newer than this edgevr's ({SCHEMA_VERSION})")
    return r


def machines(a: dict, b: dict) -> dict:
    fa, fb = a.get("fingerprint"), b.get("fingerprint")
    if not fa or not fb:
        return dict(same=False, known=False, differences=["no machine fingerprint (schema version 1 report)"])
    diff = [f"{k}: {fa.get(k)} vs {fb.get(k)}" for k in sorted((set(fa) | set(fb)) - {"id"}) if fa.get(k) != fb.get(k)]
    sa, sb = a.get("software") or {}, b.get("software") or {}
    soft = [f"{k}: {sa.get(k)} vs {sb.get(k)}" for k in sorted(set(sa) | set(sb)) if sa.get(k) != sb.get(k)]
    return dict(same=not diff, known=True, differences=diff, software_differences=soft, a=fa.get("id"), b=fb.get("id"))


def _row(name: str, xa, xb, threshold: float | None) -> dict:
    d = stats.delta_ci(xa, xb)
    row = dict(name=name, a_ms=stats.median(xa), b_ms=stats.median(xb), **d)
    row["regression"] = bool(threshold is not None and d["delta"] > threshold and d["ci"][0] > 0)
    row["improvement"] = bool(threshold is not None and d["delta"] < -threshold and d["ci"][1] < 0)
    return row


def compare(a: dict, b: dict, threshold_pct: float = 5.0, allow_cross_machine: bool = False) -> dict:
    m = machines(a, b)
    flops_only = a.get("kind") == b.get("kind") == "flops"  # counts, not timings: any machine gives the same
    if not m["same"] and not allow_cross_machine and not flops_only:
        raise EdgevrError("refusing to compare runs from different machines ("
                          + "; ".join(m["differences"]) + "): pass --allow-cross-machine to compare anyway")
    thr = threshold_pct / 100
    out = dict(machine=m, cross_machine=not m["same"] and not flops_only, threshold_pct=threshold_pct, modes={},
               ratios={})
    for mode in [k for k in a["modes"] if k in b["modes"]]:
        ma, mb = a["modes"][mode], b["modes"][mode]
        entry = dict(stages={})
        if ma.get("reps_ms") and mb.get("reps_ms"):
            entry["total"] = _row(mode, ma["reps_ms"], mb["reps_ms"], thr)
            sa, sb = ma.get("stages_reps_ms") or [], mb.get("stages_reps_ms") or []
            names = [s for s in STAGES if any(s in x for x in sa) and any(s in x for x in sb)]
            for s in names:
                entry["stages"][s] = _row(s, [x.get(s, 0.0) for x in sa], [x.get(s, 0.0) for x in sb], thr)
        for k in ("tflops_per_sample", "peak_mem_mb"):
            if ma.get(k) and mb.get(k):
                entry[k] = dict(a=ma[k], b=mb[k], delta=mb[k] / ma[k] - 1)
        out["modes"][mode] = entry
    ra, rb = a.get("ratios") or {}, b.get("ratios") or {}
    for k in [k for k in ra if k in rb]:
        if ra[k].get("per_round") and rb[k].get("per_round"):
            d = stats.delta_ci(ra[k]["per_round"], rb[k]["per_round"])
            out["ratios"][k] = dict(a=ra[k]["median"], a_ci=ra[k]["ci"], b=rb[k]["median"], b_ci=rb[k]["ci"], **d)
    out["regressions"] = [f"{mode} total" for mode, e in out["modes"].items() if e.get("total", {}).get("regression")]
    out["stage_regressions"] = [f"{mode} {s}" for mode, e in out["modes"].items()
                                for s, r in e["stages"].items() if r["regression"]]
    out["contended"] = [p for p, r in (("A", a), ("B", b)) if (r.get("noise") or {}).get("contended")]
    return out


def _pct(x: float) -> str:
    return f"{100 * x:+.1f} %"


def render(c: dict, a_name: str, b_name: str) -> str:
    lines = []
    if c["cross_machine"]:
        lines.append("WARNING: CROSS-MACHINE COMPARISON, the deltas mix hardware and code: "
                     + "; ".join(c["machine"]["differences"]))
    for p in c["contended"]:
        lines.append(f"WARNING: run {p} was contended (see its noise section): deltas are not trustworthy")
    if c["machine"].get("software_differences"):
        lines.append("software: " + "; ".join(c["machine"]["software_differences"]))
    lines += [f"A = {a_name}, B = {b_name}; delta = median(B) / median(A) - 1, 95 % bootstrap interval; "
              f"regression = slower by more than {c['threshold_pct']:g} % with the interval above 0", "",
              "| mode | stage | A ms | B ms | delta | 95 % interval | |", "|---|---|---|---|---|---|---|"]
    flag = " (cross-machine)" if c["cross_machine"] else ""
    for mode, e in c["modes"].items():
        for s, r in [("total", e.get("total"))] + list(e["stages"].items()):
            if r is None:
                continue
            mark = "REGRESSION" if r["regression"] else ("improved" if r["improvement"] else "")
            lines.append(f"| {mode} | {s} | {r['a_ms']:.1f} | {r['b_ms']:.1f} | {_pct(r['delta'])} | "
                         f"[{_pct(r['ci'][0])}, {_pct(r['ci'][1])}] | {mark}{flag} |")
    if c["ratios"]:
        lines += ["", "| ratio | A (95 % interval) | B (95 % interval) | delta | 95 % interval |",
                  "|---|---|---|---|---|"]
        for k, r in c["ratios"].items():
            lines.append(f"| {k} | {r['a']:.3f} [{r['a_ci'][0]:.3f}, {r['a_ci'][1]:.3f}] | {r['b']:.3f} "
                         f"[{r['b_ci'][0]:.3f}, {r['b_ci'][1]:.3f}] | {_pct(r['delta'])} | "
                         f"[{_pct(r['ci'][0])}, {_pct(r['ci'][1])}] |")
    extra = [f"{mode} {k}: {v['a']:.4g} -> {v['b']:.4g} ({_pct(v['delta'])})" for mode, e in c["modes"].items()
             for k, v in e.items() if k in ("tflops_per_sample", "peak_mem_mb")]
    if extra:
        lines += ["", "; ".join(extra)]
    lines.append("")
    lines.append("regressions: " + (", ".join(c["regressions"]) if c["regressions"] else "none")
                 + (f" (stages: {', '.join(c['stage_regressions'])})" if c["stage_regressions"] else ""))
    return "\n".join(lines)
