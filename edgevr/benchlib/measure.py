"""Fair measurement: every mode is warmed up, then repetitions run interleaved (A B C A B C ...), so drift and
background load hit all modes alike, and ratios are taken per round. The run stops when every ratio against
the reference is known to +-target (95 % bootstrap interval), after max_rounds, or before max_seconds would
be exceeded."""

from __future__ import annotations

import statistics
import sys
import time
from typing import Callable

from edgevr.benchlib import stats
from edgevr.benchlib.common import STAGES


def _rep(out, t0: float, t1: float, round_: int | None) -> dict:
    res = out if isinstance(out, list) else [out]
    first = res[0] if res else None
    rep = dict(ms=t1 - t0, t0_ms=t0, t1_ms=t1, round=round_)
    if first is not None and hasattr(first, "timings_ms"):
        rep.update(stages=dict(first.timings_ms), spans=[tuple(s) for s in (getattr(first, "spans", None) or [])],
                   tokens=statistics.mean(len(r.tokens) for r in res), token_ids=list(first.tokens),
                   skipped=statistics.mean(float(r.skipped_pass2) for r in res),
                   cache_hit=any(getattr(r, "cache_hit", False) for r in res))
    return rep


def ratio_pairs(modes: list[str], reference: str) -> list[tuple[str, str]]:
    """(mode, against) pairs to report: every mode against the reference (and against baseline when that is
    not the reference), and the fast modes (loop, adaptive) against naive."""
    refs = [r for r in dict.fromkeys([reference, "baseline"]) if r in modes]
    pairs = [(m, r) for r in refs for m in modes if m != r and (m, r) != ("baseline", reference)]
    if "naive" in modes:
        pairs += [(m, "naive") for m in ("loop", "adaptive") if m in modes and "naive" not in refs]
    return list(dict.fromkeys(pairs))


def ratios(reps: dict, pairs) -> dict:
    out = {}
    for m, r in pairs:
        rr = stats.round_ratios([x["ms"] for x in reps[m]], [x["ms"] for x in reps[r]])
        if rr:
            out[f"{m}/{r}"] = dict(stats.summary(rr), per_round=rr)
    return out


def interleave(runners: dict[str, Callable[[], object]], warmup: int = 1, reps: int | None = None,
               min_rounds: int = 8, max_rounds: int = 40, target: float = 0.05, max_seconds: float = 300.0,
               reference: str | None = None, clock: Callable[[], float] = time.perf_counter,
               sync: Callable[[], None] | None = None, progress: bool = False, before_rep=None,
               after_rep=None) -> dict:
    """Run each runner `warmup` times (mode by mode), then rounds of one call each, in the same order every
    round. `reps` fixes the number of rounds; otherwise rounds run until every mode/reference ratio's
    interval is within +-target (at least min_rounds, at most max_rounds). `max_seconds` bounds the whole
    thing: a round that would not fit (at the mean round time so far) is not started. Returns reps/warmup
    per mode ({ms, t0_ms, t1_ms, stages, spans, tokens, ...}), the order the calls ran in, rounds and why
    it stopped."""
    modes = list(runners)
    reference = reference if reference in modes else modes[0]
    pairs = [(m, reference) for m in modes if m != reference]
    now = (lambda: (sync(), clock())[1] * 1e3) if sync else (lambda: clock() * 1e3)  # noqa: E731
    order, warm, meas = [], {m: [] for m in modes}, {m: [] for m in modes}
    start = now()

    def call(mode, round_):
        if before_rep:
            before_rep(mode)
        t0 = now()
        out = runners[mode]()
        t1 = now()
        rep = _rep(out, t0, t1, round_)
        if after_rep:
            after_rep(mode, rep)
        return rep

    for m in modes:
        for _ in range(warmup):
            order.append(("warmup", m))
            warm[m].append(call(m, None))
    rounds, stopped, round_ms = 0, "reps", []
    want = reps if reps is not None else max_rounds
    while rounds < want:
        elapsed_s = (now() - start) / 1e3
        est = statistics.mean(round_ms) / 1e3 if round_ms else 0.0
        if rounds >= 1 and elapsed_s + est > max_seconds:
            stopped = "max_seconds"
            break
        t = now()
        for m in modes:
            order.append(("rep", m))
            meas[m].append(call(m, rounds))
        round_ms.append(now() - t)
        rounds += 1
        if progress:
            r = ratios(meas, pairs)
            worst = max((v["rel_halfwidth"] for v in r.values()), default=0.0)
            print(f"\rbench: round {rounds} ({elapsed_s + round_ms[-1] / 1e3:.0f} s), widest ratio interval "
                  f"+-{100 * worst:.1f} %   ", end="", file=sys.stderr, flush=True)
        if reps is None and rounds >= min_rounds:
            r = ratios(meas, pairs)
            if all(v["rel_halfwidth"] <= target for v in r.values()):
                stopped = "precision"
                break
    else:
        stopped = "reps" if reps is not None else "max_rounds"
    if progress:
        print(file=sys.stderr)
    return dict(reps=meas, warmup=warm, order=order, rounds=rounds, stopped_by=stopped,
                seconds=(now() - start) / 1e3, t0_ms=start)


def mode_summary(reps: list[dict], batch: int) -> dict:
    lat = [r["ms"] for r in reps]
    stages = [r.get("stages") or {} for r in reps]
    keys = [k for k in STAGES if any(k in s for s in stages)] + sorted(
        {k for s in stages for k in s if k not in STAGES})
    med = stats.median(lat)
    lo, hi = stats.bootstrap_ci(lat)
    out = dict(latency_ms_p50=med, latency_ms_p90=stats.pct(lat, 0.9), latency_ms_ci=[lo, hi],
               samples_per_s=batch * 1e3 / med, stages_ms={k: stats.median([s.get(k, 0.0) for s in stages])
                                                            for k in keys},
               reps_ms=lat, stages_reps_ms=stages)
    toks = [r["tokens"] for r in reps if r.get("tokens") is not None]
    if toks:
        out["tokens"] = statistics.mean(toks)
        if out["stages_ms"].get("decode") and out["tokens"] > 1:
            out["decode_ms_per_token"] = out["stages_ms"]["decode"] / (out["tokens"] - 1)
    hits = sum(bool(r.get("cache_hit")) for r in reps)
    if hits:  # the same frame every repetition: a frame cache would time its hits, not the loop
        out["frame_cache_hits"] = hits
    sk = [r["skipped"] for r in reps if r.get("skipped") is not None]
    if sk:
        out["skipped_fraction"] = statistics.mean(sk)
    return out
