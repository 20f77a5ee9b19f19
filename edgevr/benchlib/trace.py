"""Chrome trace-event JSON (opens in Perfetto / chrome://tracing): one track (thread) per mode, one span
per repetition, and inside it one span per stage entry, each decode step its own span when the engine
reports one (Result.spans); engines that report only per-stage totals (timings_ms) get their stages laid
end to end from the repetition's start, marked synthetic."""

from __future__ import annotations

import json

from edgevr.benchlib.common import STAGES

PID = 1


def stage_spans(rep: dict) -> tuple[list[tuple[str, float, float]], bool]:
    """(stage, start_ms, end_ms) of one repetition, and whether they are measured (True) or synthesised
    from timings_ms (False)."""
    spans = rep.get("spans") or []
    if spans:
        return [(s, float(a), float(b)) for s, a, b in spans], True
    out, t = [], rep["t0_ms"]
    stages = rep.get("stages") or {}
    for s in [k for k in STAGES if k in stages] + [k for k in stages if k not in STAGES]:
        out.append((s, t, t + stages[s]))
        t += stages[s]
    return out, False


def events(reps: dict, t0_ms: float, warmup: dict | None = None, meta: dict | None = None) -> dict:
    """reps / warmup: {mode: [rep]} with rep = {t0_ms, t1_ms, spans | stages, ...} on perf_counter's clock
    in ms. Returns the trace object ({"traceEvents": [...], ...}), timestamps in µs from t0_ms."""
    ev = [dict(ph="M", pid=PID, name="process_name", args=dict(name="edgevr bench"))]
    modes = list(dict.fromkeys([*(warmup or {}), *reps]))
    sources = set()
    for tid, mode in enumerate(modes, 1):
        ev.append(dict(ph="M", pid=PID, tid=tid, name="thread_name", args=dict(name=mode)))
        ev.append(dict(ph="M", pid=PID, tid=tid, name="thread_sort_index", args=dict(sort_index=tid)))
        for kind, group in (("warmup", (warmup or {}).get(mode, [])), ("rep", reps.get(mode, []))):
            for i, rep in enumerate(group):
                us = lambda ms: round((ms - t0_ms) * 1e3, 3)  # noqa: E731
                ev.append(dict(ph="X", pid=PID, tid=tid, cat=kind, name=f"{mode} {kind} {i}", ts=us(rep["t0_ms"]),
                               dur=round((rep["t1_ms"] - rep["t0_ms"]) * 1e3, 3),
                               args=dict(round=rep.get("round"), tokens=rep.get("tokens"))))
                spans, measured = stage_spans(rep)
                sources.add("Result.spans" if measured else "timings_ms")
                step = {}
                for s, a, b in spans:
                    args = dict(synthetic=not measured)
                    if s == "decode" and measured:  # one span per decode step from the engine
                        step[s] = step.get(s, -1) + 1
                        args["step"] = step[s]
                    ev.append(dict(ph="X", pid=PID, tid=tid, cat="stage", name=s, ts=us(a),
                                   dur=round((b - a) * 1e3, 3), args=args))
    return dict(traceEvents=ev, displayTimeUnit="ms",
                metadata=dict(meta or {}, spans_source=sorted(sources), clock="perf_counter"))


def write(path: str, trace: dict) -> None:
    with open(path, "w") as f:
        json.dump(trace, f)
