"""`edgevr bench`: the report's schema, its ratios, and FLOPs extrapolated from cut-down models equal to the
executed count of the whole model."""

import json

import pytest
from conftest import tiny_backbone

from edgevr.bench import PROMPT, count_flops, flops_by_extrapolation, frames
from edgevr.cli import main
from edgevr.reasoner import resolve_reasoner
from edgevr.runtime import Engine


def test_bench_json_table_and_plot(tmp_path, capsys):
    out, png = tmp_path / "b.json", tmp_path / "b.png"
    code = main(["bench", "--model", "tiny-qwen2.5-vl", "--image-size", "112x84", "--reps", "2", "--warmup", "0",
                 "--max-new-tokens", "3", "--json", str(out), "--plot", str(png)])
    assert code == 0
    table = capsys.readouterr().out
    assert table.startswith("| mode |") and all(f"| {m} |" in table for m in ("baseline", "naive", "loop"))
    r = json.loads(out.read_text())
    assert set(r["modes"]) == {"baseline", "naive", "loop", "adaptive"}
    for m in r["modes"].values():
        for k in ("latency_ms_p50", "latency_ms_p90", "samples_per_s", "tflops_per_sample", "peak_mem_mb",
                  "stages_ms", "latency_vs_baseline"):
            assert k in m
        assert len(m["reps_ms"]) == 2 and m["latency_ms_p90"] >= m["latency_ms_p50"] > 0
    loop, base = r["modes"]["loop"], r["modes"]["baseline"]
    assert {"vision", "pass1", "reasoner+reencode", "pass2", "decode"} <= set(loop["stages_ms"])
    assert base["latency_vs_baseline"] == 1.0
    assert loop["flops_vs_baseline"] > 1.0 and r["modes"]["naive"]["flops_vs_baseline"] > loop["flops_vs_baseline"]
    assert r["params"]["backbone"] > r["params"]["reasoner"] > 0
    assert "cpus" in r["machine"] and r["command"].startswith("edgevr bench")
    assert 0.0 <= r["modes"]["adaptive"]["skipped_fraction"] <= 1.0
    assert png.stat().st_size > 1000


def test_flops_extrapolation_matches_the_executed_count():
    modes = ["baseline", "naive", "loop"]
    est = flops_by_extrapolation("tiny-qwen2.5-vl", modes, (112, 84), max_new_tokens=3, tau=0.5)
    bb = tiny_backbone("tiny-qwen2.5-vl")
    bb.eos_ids = set()
    bb.model.generation_config.eos_token_id = None
    eng = Engine(bb, resolve_reasoner("random:0", bb))
    for m in modes:
        executed = count_flops(eng, frames(1, (112, 84)), [PROMPT], m, 0.5, 3)
        assert est[m] == pytest.approx(executed, rel=1e-9), m


def test_flops_only_on_the_7b_shapes_needs_no_weights(monkeypatch, capsys):
    import edgevr.bench as bench

    seen = {}

    def fake(name, modes, *a, **k):  # the extrapolation itself is checked above; here: wiring and params
        seen["name"] = name
        return {m: 1e12 * (i + 1) for i, m in enumerate(modes)}

    monkeypatch.setattr(bench, "flops_by_extrapolation", fake)
    assert main(["bench", "--model", "qwen2.5-vl-7b", "--flops-only", "--modes", "baseline,loop"]) == 0
    out = capsys.readouterr().out
    assert seen["name"] == "qwen2.5-vl-7b" and "| loop | 2.000 | 2.000 |" in out
    pct = float(out.split("(")[1].split("%")[0])
    assert 1.0 < pct < 1.7  # the paper's reasoner share at the 7B shapes


def test_bench_on_the_onnx_backend(tmp_path, capsys):
    from export_fixtures import artifact

    out = tmp_path / "onnx.json"
    code = main(["bench", "--backend", "onnx", "--artifact", str(artifact("tiny-qwen2.5-vl")), "--image-size",
                 "112x84", "--reps", "2", "--warmup", "0", "--max-new-tokens", "3", "--json", str(out)])
    assert code == 0
    r = json.loads(out.read_text())
    assert r["backend"] == "onnx" and set(r["modes"]) == {"baseline", "loop", "adaptive"}  # naive is torch-only
    assert {"vision", "pass1", "reasoner+reencode", "pass2", "decode"} <= set(r["modes"]["loop"]["stages_ms"])
    assert r["modes"]["loop"]["latency_vs_baseline"] > 0
    assert main(["bench", "--backend", "onnx", "--artifact", str(tmp_path / "missing")]) == 2
