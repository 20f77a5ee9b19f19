"""`edgevr bench`: interleaved rounds, per-round ratios with bootstrap intervals, the contention verdict, the
trace's structure, --compare (regressions, cross-machine refusal), per-mode memory, and FLOPs counted with
meta-device layers equal to the executed count of the whole model."""

import copy
import json
import random

import numpy as np
import pytest
from conftest import tiny_backbone

from edgevr.bench import PROMPT, count_flops, frames
from edgevr.benchlib import measure, memory, noise, stats, trace
from edgevr.benchlib.flops import count_flops_shapes
from edgevr.cli import main
from edgevr.reasoner import resolve_reasoner
from edgevr.runtime import Engine

QUICK = ["--image-size", "112x84", "--max-new-tokens", "3", "--noise-window", "0.05", "--threads", "1"]


# --- interleaving and statistics (fake runners, fake clock: nothing timed) ------------------------------------
class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def fake_runners(clock, costs, calls=None, jitter=None):
    def make(name, cost):
        def run():
            if calls is not None:
                calls.append(name)
            clock.t += cost * (jitter() if jitter else 1.0)
        return run
    return {k: make(k, c) for k, c in costs.items()}


def test_warmup_per_mode_then_interleaved_rounds():
    clock, calls = FakeClock(), []
    run = measure.interleave(fake_runners(clock, dict(A=0.1, B=0.2, C=0.3), calls), warmup=2, reps=3, clock=clock)
    assert calls == ["A", "A", "B", "B", "C", "C"] + ["A", "B", "C"] * 3
    assert [m for k, m in run["order"] if k == "rep"] == ["A", "B", "C"] * 3
    assert run["rounds"] == 3 and run["stopped_by"] == "reps"
    assert [r["round"] for r in run["reps"]["B"]] == [0, 1, 2] and len(run["warmup"]["C"]) == 2
    r = measure.ratios(run["reps"], [("B", "A"), ("C", "A")])
    assert r["B/A"]["median"] == pytest.approx(2.0) and r["C/A"]["per_round"] == pytest.approx([3.0] * 3)


def test_auto_rounds_stop_on_precision_on_max_rounds_or_before_max_seconds():
    clock = FakeClock()
    quiet = measure.interleave(fake_runners(clock, dict(A=0.1, B=0.2)), warmup=1, min_rounds=8, max_rounds=40,
                               target=0.05, clock=clock)
    assert quiet["stopped_by"] == "precision" and quiet["rounds"] == 8
    rng = random.Random(0)
    noisy = measure.interleave(fake_runners(clock, dict(A=0.1, B=0.2), jitter=lambda: rng.uniform(0.3, 3.0)),
                               warmup=0, min_rounds=4, max_rounds=12, target=0.01, clock=clock)
    assert noisy["stopped_by"] == "max_rounds" and noisy["rounds"] == 12
    bounded = measure.interleave(fake_runners(clock, dict(A=0.5, B=0.5)), warmup=0, reps=100, max_seconds=3.5,
                                 clock=clock)
    assert bounded["stopped_by"] == "max_seconds" and bounded["rounds"] == 3  # a 4th round would end at 4 s


def test_per_round_ratio_interval_covers_the_true_ratio_under_drift():
    """Machine speed drifts 3x over the run and each call has 5 % noise: the per-round ratio's interval covers
    the true 1.8 in nearly all of 200 seeded runs, while timing the modes one after another is biased."""
    true, n, covered = 1.8, 20, 0
    for seed in range(200):
        rng = np.random.default_rng(seed)
        drift = np.linspace(1.0, 3.0, n)
        base = 100 * drift * rng.lognormal(0, 0.05, n)
        loop = true * 100 * drift * rng.lognormal(0, 0.05, n)
        lo, hi = stats.bootstrap_ci(stats.round_ratios(list(loop), list(base)), seed=seed)
        covered += lo <= true <= hi
    assert covered >= 180
    s = stats.summary(stats.round_ratios(list(loop), list(base)))
    assert s["rel_halfwidth"] < 0.05
    drift2 = np.linspace(1.0, 3.0, 2 * n)  # sequential: all baseline reps, then all loop reps
    seq = stats.median(true * 100 * drift2[n:]) / stats.median(100 * drift2[:n])
    assert not s["ci"][0] <= seq <= s["ci"][1]


def test_delta_interval_sees_a_10_percent_slowdown():
    rng = np.random.default_rng(1)
    a, b = 100 * rng.lognormal(0, 0.03, 15), 110 * rng.lognormal(0, 0.03, 15)
    d = stats.delta_ci(a, b)
    assert 0.0 < d["ci"][0] < 0.10 < d["ci"][1] < 0.2 and d["delta"] == pytest.approx(0.10, abs=0.03)


# --- noise -------------------------------------------------------------------------------------------------------
def _reading(load=0.1, share=0.0, cpus=2):
    return dict(loadavg=[load, load, load], usable_cpus=cpus, cpu_mhz=[2400.0] * cpus, threads={},
                cpu=dict(other_cores=share * cpus, other_share=share))


def test_contention_verdict():
    narrow = {"loop/baseline": dict(rel_halfwidth=0.02, n=10)}
    assert noise.assess(_reading(), _reading()["cpu"], _reading(), narrow)["contended"] is False
    busy = dict(_reading(load=3.7), threads=dict(torch_intra_op=2))
    v = noise.assess(busy, None, _reading(), narrow)
    assert v["contended"] and "load average 3.7 on 2 cores" in v["warning"]
    assert any("--threads 1" in n for n in v["notes"])
    ours = noise.assess(busy, None, _reading(), narrow, own_load=True)  # the load was the run's memory children
    assert not ours["contended"] and any("load average not judged" in n for n in ours["notes"])
    assert noise.assess(busy, dict(other_cores=1.2, other_share=0.6), _reading(), narrow, own_load=True)["contended"]
    assert noise.assess(_reading(), dict(other_cores=1.2, other_share=0.6), _reading(), narrow)["contended"]
    wide = noise.assess(_reading(), None, _reading(), {"loop/baseline": dict(rel_halfwidth=0.14, n=10)})
    assert wide["contended"] and "+-14 %" in wide["warning"]
    short = noise.assess(_reading(), None, _reading(), {"loop/baseline": dict(rel_halfwidth=0.0, n=2)})
    assert not short["contended"] and not short["trustworthy"] and short["warning"].startswith("WARNING: too short")


def test_noise_readers_on_this_machine():
    s = noise.sample(0.05)
    assert s["usable_cpus"] >= 1 and s["cpu"]["other_share"] >= 0.0 and "torch_intra_op" in s["threads"]


def test_contended_run_says_so_above_the_table_and_in_the_json(monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(noise, "loadavg", lambda: [9.0, 8.0, 7.0])
    monkeypatch.setattr(noise, "usable_cpus", lambda: 2)
    out = tmp_path / "b.json"
    assert main(["bench", "--model", "tiny-qwen2.5-vl", "--modes", "baseline,loop", "--reps", "2", "--warmup", "0",
                 "--memory", "off", "--no-flops", "--no-hf-generate", "--json", str(out)] + QUICK) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert first.startswith("WARNING: contended run") and "load average 9.0 on 2 cores" in first
    r = json.loads(out.read_text())
    assert r["noise"]["contended"] is True and r["noise"]["warning"] == first


# --- the whole command on the torch backend ---------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("bench")
    out, png, tr = d / "b.json", d / "b.png", d / "trace.json"
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(["bench", "--model", "tiny-qwen2.5-vl", "--reps", "3", "--warmup", "1", "--memory", "inprocess",
                     "--modes", "baseline,naive,loop,adaptive", "--hf-generate", "--flops",
                     "--json", str(out), "--plot", str(png), "--trace", str(tr)] + QUICK)
    assert code == 0
    return dict(table=buf.getvalue(), report=json.loads(out.read_text()), trace=json.loads(tr.read_text()), png=png,
                json=out)


def test_bench_report_schema_ratios_and_plot(tiny_run):
    r, table = tiny_run["report"], tiny_run["table"]
    lines = table.splitlines()
    assert lines[0].startswith("WARNING: contended") == r["noise"]["contended"]
    assert lines[0].startswith("WARNING") == (not r["noise"]["trustworthy"])
    assert any(ln.startswith("| mode |") for ln in lines)
    assert all(f"| {m} |" in table for m in ("baseline", "naive", "loop"))
    assert r["schema_version"] == 2 and r["fingerprint"]["id"] and r["fingerprint"]["cpus"] >= 1
    assert set(r["modes"]) == {"baseline", "naive", "loop", "adaptive"} and "hf_generate" in r
    assert r["measurement"]["rounds"] == 3 and r["measurement"]["interleaved"]
    for m in r["modes"].values():
        for k in ("latency_ms_p50", "latency_ms_p90", "latency_ms_ci", "samples_per_s", "tflops_per_sample",
                  "peak_mem_mb", "stages_ms", "latency_vs_baseline", "latency_vs_baseline_ci"):
            assert k in m
        assert len(m["reps_ms"]) == 3 and m["latency_ms_p90"] >= m["latency_ms_p50"] > 0
    lb = r["ratios"]["loop/baseline"]
    assert len(lb["per_round"]) == 3 and lb["ci"][0] <= lb["median"] <= lb["ci"][1]
    assert r["modes"]["loop"]["latency_vs_baseline"] == lb["median"] and "loop/naive" in r["ratios"]
    loop, base = r["modes"]["loop"], r["modes"]["baseline"]
    assert {"vision", "pass1", "reasoner+reencode", "pass2", "decode"} <= set(loop["stages_ms"])
    assert base["latency_vs_baseline"] == 1.0
    assert loop["flops_vs_baseline"] > 1.0 and r["modes"]["naive"]["flops_vs_baseline"] > loop["flops_vs_baseline"]
    assert r["params"]["backbone"] > r["params"]["reasoner"] > 0
    assert "cpus" in r["machine"] and r["command"].startswith("edgevr bench")
    assert 0.0 <= r["modes"]["adaptive"]["skipped_fraction"] <= 1.0
    assert r["paper_table3"]["baseline"]["samples_per_s"] == 4.24
    assert r["paper_table3"]["ours"]["ratios"]["throughput"] > 0
    assert "paper Table 3" in table and "loop/baseline:" in table
    for k in ("before", "during", "after"):
        assert k in r["noise"]
    assert tiny_run["png"].stat().st_size > 1000


def _check_trace(t, modes, rounds):
    ev = t["traceEvents"]
    names = {e["tid"]: e["args"]["name"] for e in ev if e["ph"] == "M" and e["name"] == "thread_name"}
    assert sorted(names.values()) == sorted(modes)  # one track per mode
    xs = [e for e in ev if e["ph"] == "X"]
    assert all(e["dur"] >= 0 and e["pid"] == 1 and e["tid"] in names for e in xs)
    for tid, mode in names.items():
        reps = [e for e in xs if e["tid"] == tid and e["cat"] == "rep"]
        assert len(reps) == rounds
        for s in [e for e in xs if e["tid"] == tid and e["cat"] == "stage"]:
            parents = [p for p in reps + [e for e in xs if e["tid"] == tid and e["cat"] == "warmup"]
                       if p["ts"] - 1e-3 <= s["ts"] and s["ts"] + s["dur"] <= p["ts"] + p["dur"] + 1e-3]
            assert len(parents) == 1, (mode, s)  # every stage span nests in exactly one repetition
    return {names[e["tid"]]: {x["name"] for x in xs if x["tid"] == e["tid"] and x["cat"] == "stage"}
            for e in xs}


def _decode_steps(t, mode, n):
    """The engine's spans (one per decode step) made it into the trace: n steps in every repetition."""
    assert "Result.spans" in t["metadata"]["spans_source"]
    tid = next(e["tid"] for e in t["traceEvents"] if e["ph"] == "M" and e.get("args", {}).get("name") == mode)
    xs = [e for e in t["traceEvents"] if e["ph"] == "X" and e["tid"] == tid]
    for rep in [e for e in xs if e["cat"] == "rep"]:
        steps = [e["args"]["step"] for e in xs
                 if e["name"] == "decode" and rep["ts"] <= e["ts"] <= rep["ts"] + rep["dur"]]
        assert steps == list(range(n)), steps


def test_trace_has_one_track_per_mode_and_nested_stage_spans(tiny_run):
    stages = _check_trace(tiny_run["trace"], ["baseline", "naive", "loop", "adaptive", "hf_generate"], 3)
    assert {"preprocess", "vision", "pass1", "reasoner+reencode", "pass2", "decode"} <= stages["loop"]
    _decode_steps(tiny_run["trace"], "loop", 3 - 1)  # the first token comes from pass 2's logits
    assert stages["hf_generate"] == {"generate"}


def test_trace_events_from_engine_spans_one_per_decode_step():
    reps = {"loop": [dict(t0_ms=10.0, t1_ms=20.0, round=0, spans=[("vision", 10.5, 12.0), ("pass1", 12.0, 14.0),
                                                                     ("decode", 14.0, 15.0), ("decode", 15.0, 16.0),
                                                                     ("decode", 16.0, 19.0)])]}
    t = trace.events(reps, t0_ms=10.0)
    dec = [e for e in t["traceEvents"] if e.get("name") == "decode"]
    assert [e["args"]["step"] for e in dec] == [0, 1, 2] and [e["ts"] for e in dec] == [4000.0, 5000.0, 6000.0]
    assert t["metadata"]["spans_source"] == ["Result.spans"] and not dec[0]["args"]["synthetic"]
    _check_trace(t, ["loop"], 1)
    fallback = trace.events({"loop": [dict(t0_ms=0.0, t1_ms=9.0, stages={"pass1": 2.0, "vision": 3.0})]}, 0.0)
    spans = [(e["name"], e["ts"], e["dur"]) for e in fallback["traceEvents"] if e.get("cat") == "stage"]
    assert spans == [("vision", 0.0, 3000.0), ("pass1", 3000.0, 2000.0)]  # stage order, end to end
    assert fallback["metadata"]["spans_source"] == ["timings_ms"]


# --- --compare ---------------------------------------------------------------------------------------------------
def _steady(report):
    """The real report's schema with repetitions replaced by steady ones (the real ones are as noisy as the
    machine: this test is about compare's logic, not about this machine's noise)."""
    r = copy.deepcopy(report)
    for m in r["modes"].values():
        m["reps_ms"] = [100.0 * (1 + 0.01 * i) for i in (0, 1, -1, 2, -2, 0.5)]
        m["stages_reps_ms"] = [{k: 10.0 * (1 + 0.01 * i) for k in m["stages_ms"]} for i in (0, 1, -1, 2, -2, 0.5)]
    return r


def _slower(report, mode, factor):
    r = copy.deepcopy(report)
    m = r["modes"][mode]
    m["reps_ms"] = [x * factor for x in m["reps_ms"]]
    m["stages_reps_ms"] = [{k: v * factor for k, v in s.items()} for s in m["stages_reps_ms"]]
    return r


def _write(tmp_path, name, r):
    p = tmp_path / name
    p.write_text(json.dumps(r))
    return str(p)


def test_compare_marks_regressions_and_fails_on_them(tiny_run, tmp_path, capsys):
    a = _steady(tiny_run["report"])
    pa, pb = _write(tmp_path, "a.json", a), _write(tmp_path, "b.json", _slower(a, "loop", 1.5))
    assert main(["bench", "--compare", pa, pa, "--fail-on-regression", "10"]) == 0
    assert "regressions: none" in capsys.readouterr().out
    assert main(["bench", "--compare", pa, pb]) == 0  # marked, but no exit code without --fail-on-regression
    out = capsys.readouterr().out
    assert "REGRESSION" in out and "| loop | total |" in out
    cj = tmp_path / "c.json"
    assert main(["bench", "--compare", pa, pb, "--fail-on-regression", "10", "--json", str(cj)]) == 1
    c = json.loads(cj.read_text())
    assert c["regressions"] == ["loop total"] and c["modes"]["loop"]["total"]["delta"] == pytest.approx(0.5)
    assert c["modes"]["loop"]["total"]["ci"][0] > 0.1 and c["modes"]["baseline"]["total"]["regression"] is False
    assert c["stage_regressions"] and all(s.startswith("loop ") for s in c["stage_regressions"])
    assert main(["bench", "--compare", _write(tmp_path, "raw.json", tiny_run["report"]), str(tiny_run["json"])]) == 0
    assert main(["bench", "--compare", pb, pa, "--fail-on-regression", "10"]) == 0  # faster is no regression


def test_compare_refuses_or_flags_other_machines(tiny_run, tmp_path, capsys):
    a = tiny_run["report"]
    b = copy.deepcopy(a)
    b["fingerprint"] = dict(b["fingerprint"], cpu_model="Some Other CPU", id="0123456789ab")
    pa, pb = _write(tmp_path, "a.json", a), _write(tmp_path, "b.json", b)
    assert main(["bench", "--compare", pa, pb]) == 2
    assert "refusing to compare runs from different machines" in capsys.readouterr().err
    assert main(["bench", "--compare", pa, pb, "--allow-cross-machine"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("WARNING: CROSS-MACHINE") and "(cross-machine)" in out
    old = copy.deepcopy(a)
    del old["fingerprint"], old["schema_version"]  # a first-version report: machine unknown, refused too
    assert main(["bench", "--compare", _write(tmp_path, "old.json", old), pa]) == 2
    fa, fb = (dict(schema_version=2, kind="flops", fingerprint=f, modes={"loop": {"tflops_per_sample": 12.96}})
              for f in (a["fingerprint"], b["fingerprint"]))
    assert main(["bench", "--compare", _write(tmp_path, "fa.json", fa), _write(tmp_path, "fb.json", fb)]) == 0
    assert "tflops_per_sample: 12.96 -> 12.96" in capsys.readouterr().out  # counts compare across machines


def test_bad_bench_arguments_are_one_line_errors(tmp_path, capsys):
    assert main(["bench", "--reps", "0"]) == 2
    assert main(["bench", "--fail-on-regression", "5"]) == 2
    assert main(["bench", "--modes", "baseline,loop", "--reference", "naive"]) == 2
    assert main(["bench", "--compare", str(tmp_path / "x.json"), str(tmp_path / "y.json")]) == 2
    assert "file not found" in capsys.readouterr().err


# --- memory ------------------------------------------------------------------------------------------------------
def test_peak_memory_in_a_fresh_process_per_mode():
    from edgevr.benchlib.common import BenchConfig

    cfg = BenchConfig(model="tiny-qwen2.5-vl", modes=["loop"], image_size=(112, 84), max_new_tokens=2, threads=1)
    got = memory.subprocess_peaks(cfg, ["loop"])["loop"]
    assert "error" not in got, got
    assert got["method"] == "subprocess" and got["peak_rss_mb"] >= got["loaded_rss_mb"] > 50


# --- FLOPs -------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["tiny-qwen2.5-vl", "tiny-gemma3", "tiny-llava-ov-1.5"])
def test_meta_layer_flops_equal_the_executed_count(name):
    modes = ["baseline", "naive", "loop"]
    est = count_flops_shapes(name, modes, (112, 84), max_new_tokens=3, tau=0.5)
    bb = tiny_backbone(name)
    bb.eos_ids = set()
    bb.model.generation_config.eos_token_id = None
    eng = Engine(bb, resolve_reasoner("random:0", bb))
    for m in modes:
        executed = count_flops(eng, frames(1, (112, 84)), [PROMPT], m, 0.5, 3)
        assert est[m] == executed, m


def test_flops_only_on_the_7b_shapes_stays_small(tmp_path, capsys):
    memory.reset_hwm()
    out = tmp_path / "f.json"
    assert main(["bench", "--model", "qwen2.5-vl-7b", "--flops-only", "--modes", "baseline,loop",
                 "--max-new-tokens", "1", "--image-size", "112x84", "--json", str(out)]) == 0
    cap = capsys.readouterr()
    assert "flops: [1/2] baseline" in cap.err and "flops: [2/2] loop" in cap.err  # progress
    r = json.loads(out.read_text())
    assert r["peak_rss_mb"] < 2048 and r["schema_version"] == 2
    assert r["layers_on_meta"] == dict(layers=28 + 32, all_on_meta=True)  # text layers + vision blocks
    assert r["real_weight_mb"] < 400  # embedding at the tokenizer's size, patch embed, merger, norms
    assert 1.0 < r["modes"]["loop"]["flops_vs_baseline"] < 3.0 and r["modes"]["baseline"]["tflops_per_sample"] > 1.0
    pct = float(cap.out.split("(")[1].split("%")[0])
    assert 1.0 < pct < 1.7  # the paper's reasoner share at the 7B shapes


# --- the onnx backend --------------------------------------------------------------------------------------------
def test_bench_on_the_onnx_backend(tmp_path, capsys):
    from export_fixtures import artifact

    out, tr = tmp_path / "onnx.json", tmp_path / "trace.json"
    code = main(["bench", "--backend", "onnx", "--artifact", str(artifact("tiny-qwen2.5-vl")), "--reps", "2",
                 "--modes", "baseline,loop,adaptive", "--warmup", "0", "--memory", "off", "--json", str(out),
                 "--trace", str(tr)] + QUICK)
    assert code == 0
    r = json.loads(out.read_text())
    assert r["backend"] == "onnx" and set(r["modes"]) == {"baseline", "loop", "adaptive"}  # naive is torch-only
    assert {"vision", "pass1", "reasoner+reencode", "pass2", "decode"} <= set(r["modes"]["loop"]["stages_ms"])
    assert r["modes"]["loop"]["latency_vs_baseline"] > 0
    stages = _check_trace(json.loads(tr.read_text()), ["baseline", "loop", "adaptive"], 2)
    assert {"vision", "pass1", "pass2", "decode"} <= stages["loop"]
    _decode_steps(json.loads(tr.read_text()), "loop", 3 - 1)
    assert main(["bench", "--backend", "onnx", "--artifact", str(tmp_path / "missing")]) == 2


def test_json_schema_reports_the_constraint_cost_per_token(tmp_path, capsys):
    schema = tmp_path / "s.json"
    schema.write_text(json.dumps({"type": "object", "properties": {"action": {"enum": ["stay", "forward"]}},
                                  "required": ["action"]}))
    out = tmp_path / "c.json"
    assert main(["bench", "--model", "tiny-qwen2.5-vl", "--modes", "baseline,loop", "--reps", "2", "--warmup", "1",
                 "--memory", "subprocess", "--no-hf-generate", "--json", str(out), "--json-schema", str(schema)]
                + QUICK + ["--max-new-tokens", "24"]) == 0
    table = capsys.readouterr().out
    r = json.loads(out.read_text())
    assert list(r["modes"]) == ["baseline", "loop", "baseline+schema", "loop+schema"]
    for m in ("baseline+schema", "loop+schema"):
        c, free = r["constraint"][m], r["modes"][m.split("+")[0]]
        assert r["modes"][m]["stages_ms"]["constraint"] > 0 and "constraint" not in free["stages_ms"]
        assert c["constraint_ms_per_token"] > 0 and c["cost_vs_decode_step"] == pytest.approx(
            c["constraint_ms_per_token"] / r["modes"][m]["decode_ms_per_token"])
        assert c["latency_vs_free"] == r["ratios"][f"{m}/{m.split('+')[0]}"]["median"]
        assert r["modes"][m]["peak_mem_mb"] > 0 and "tflops_per_sample" not in r["modes"][m]
        assert f"constraint ({m}):" in table
    assert r["modes"]["loop+schema"]["tokens"] < 24  # the schema's JSON ended: its tokens, not max_new_tokens
    (tmp_path / "bad.json").write_text("{")
    assert main(["bench", "--json-schema", str(tmp_path / "bad.json")]) == 2
    assert "not valid JSON" in capsys.readouterr().err


# --- the first command: a budget for the whole run, its precision printed -----------------------------------------
def test_the_budget_covers_loading_flops_and_memory_and_the_rounds_get_the_rest(tmp_path, capsys):
    out = tmp_path / "b.json"
    assert main(["bench", "--model", "tiny-qwen2.5-vl", "--modes", "baseline,loop", "--warmup", "0",
                 "--max-seconds", "0.5", "--flops", "--json", str(out)] + QUICK) == 0
    r = json.loads(out.read_text())
    # loading, the FLOP count and both memory children ran before the rounds and used the budget up: one round
    assert r["measurement"]["stopped_by"] == "max_seconds" and r["measurement"]["rounds"] == 1
    assert r["wall_s"]["rounds_budget"] == 0.0 and r["wall_s"]["budget"] == 0.5
    assert all(m["peak_mem_mb"] > 50 and m["tflops_per_sample"] > 0 for m in r["modes"].values())
    assert "precision: 1 round(s), no interval yet; stopped by max_seconds: --max-seconds 2 narrows it" \
        in capsys.readouterr().out


def test_the_precision_line_names_the_widest_interval_and_the_target(tiny_run):
    line = next(ln for ln in tiny_run["table"].splitlines() if ln.startswith("precision:"))
    widest = max(tiny_run["report"]["ratios"].items(), key=lambda kv: kv[1]["rel_halfwidth"])
    assert f"+-{100 * widest[1]['rel_halfwidth']:.1f} % (the widest, {widest[0]})" in line
    assert "over 3 rounds; target +-10 %" in line and "the run took" in line


def test_the_default_run_is_the_first_command_budget():
    from edgevr.benchlib.common import BenchConfig

    assert BenchConfig().max_seconds == 60.0 and BenchConfig().target == 0.10
    assert BenchConfig().modes == ["baseline", "loop"] and not BenchConfig().hf_generate  # loop against plain
    assert not BenchConfig().flops  # opt-in: the counter costs several calls' time


def test_memory_children_run_side_by_side_and_report_each_mode():
    from edgevr.benchlib.common import BenchConfig

    cfg = BenchConfig(model="tiny-qwen2.5-vl", modes=["baseline", "loop"], image_size=(112, 84), max_new_tokens=2,
                      threads=1)
    collect = memory.start_peaks(cfg, ["baseline", "loop", "nosuchmode"])  # all three started before any is read
    got = collect()
    assert got["baseline"]["peak_rss_mb"] > 50 and got["loop"]["peak_rss_mb"] > 50
    assert "memory subprocess for nosuchmode failed" in got["nosuchmode"]["error"]


def test_process_age_counts_from_the_process_start():
    import time

    from edgevr.benchlib.env import process_age_s

    a = process_age_s()
    time.sleep(0.05)
    assert 0.0 < a < process_age_s()
