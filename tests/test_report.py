"""`edgevr report` lays out Tables 1-3 from run directories and bench JSON."""

import json
from dataclasses import replace

import pytest
from test_eval import Scripted, cli  # noqa: F401  (cli is a fixture)

from edgevr.eval import EvalConfig, run_eval
from edgevr.report import ROWS

BENCH = {
    "modes": {m: {"latency_ms_p50": p50, "latency_ms_p90": p50 * 1.2, "samples_per_s": 1000 / p50,
                  "tflops_per_sample": tf, "peak_mem_mb": mem, "stages_ms": {"vision": 1.0, "pass1": 2.0}}
              for m, p50, tf, mem in (("baseline", 10.0, 6.86, 900.0), ("loop", 16.0, 12.4, 1010.0))},
    "params": {"backbone": 440000, "reasoner": 12000},
    "machine": {"cpu": "test", "gpu": None},
    "command": "edgevr bench --model tiny-qwen2.5-vl --json b.json",
    "model": "tiny-qwen2.5-vl",
}


def _runs(tmp_path):
    """Run directories as eval/ablate leave them, from scripted engines (report only reads summaries)."""
    base = EvalConfig("intentions", model="tiny-qwen2.5-vl", synthetic_n=50, size=(64, 36))
    for model, reply in (("tiny-qwen2.5-vl", "B"), ("tiny-gemma3", "C")):
        for row in ROWS:
            cfg = replace(base, model=model, mode=row.mode, order=row.order, ablation=row.ablation,
                          out=str(tmp_path / "runs" / model / row.key))
            run_eval(cfg, engine=Scripted(lambda p, i, r=reply, loop=row.mode != "baseline": r if loop else "A"),
                     progress=False)
    run_eval(EvalConfig("navigation", model="tiny-qwen2.5-vl", mode="loop", episodes=2, max_steps=2, size=(32, 24),
                        out=str(tmp_path / "runs" / "nav")),
             engine=Scripted(lambda p, i: '{"action": "forward"}'), progress=False)
    bench = tmp_path / "bench.json"
    bench.write_text(json.dumps(BENCH))
    return tmp_path / "runs", bench


def test_report_builds_all_three_tables(cli, tmp_path):
    runs, bench = _runs(tmp_path)
    out = tmp_path / "report"
    assert cli(["report", "--runs", str(runs), "--bench", str(bench), "--out", str(out)]) == 0
    rep = json.loads((out / "report.json").read_text())

    def summary(*parts):
        return json.loads(runs.joinpath(*parts, "summary.json").read_text())

    t1 = {(r["model"], r["variant"]): r["metrics"] for r in rep["table1"]["rows"]}
    assert rep["table1"]["tasks"] == ["intentions", "navigation"]
    for model in ("tiny-qwen2.5-vl", "tiny-gemma3"):
        assert t1[(model, "plain")]["intentions"]["accuracy"] == summary(model, "plain-image_first")["accuracy"]
        assert t1[(model, "loop")]["intentions"]["accuracy"] == summary(model, "loop-image_first")["accuracy"]
    assert t1[("tiny-qwen2.5-vl", "loop")]["navigation"]["mean_final_distance"] == \
        summary("nav")["mean_final_distance"]

    assert [(g["model"], g["task"]) for g in rep["table2"]] == [("tiny-gemma3", "intentions"),
                                                                ("tiny-qwen2.5-vl", "intentions")]
    for g in rep["table2"]:
        assert [r["row"] for r in g["rows"]] == [r.key for r in ROWS]
        for r in g["rows"]:
            assert r["accuracy"] == summary(g["model"], r["row"])["accuracy"]

    keys = ("tflops_per_sample", "samples_per_s", "peak_mem_mb")
    assert [(r["mode"],) + tuple(r[k] for k in keys) for r in rep["table3"]] == [
        (m,) + tuple(BENCH["modes"][m][k] for k in keys) for m in ("baseline", "loop")]
    assert rep["table3"][0]["params_backbone"] == 440000

    md = (out / "report.md").read_text()
    assert "## Table 1" in md and "## Table 2" in md and "## Table 3" in md
    assert "| tiny-qwen2.5-vl | loop | 12.4 | 62.50 | 1010 |" in md
    png = (out / "report.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


@pytest.mark.parametrize("bench, problem", [("{not json", "not valid JSON"), ('{"modes": {}}', "'modes' object")])
def test_report_rejects_bad_inputs(cli, tmp_path, capsys, bench, problem):
    (tmp_path / "b.json").write_text(bench)
    assert cli(["report", "--bench", str(tmp_path / "b.json"), "--out", str(tmp_path / "r")]) == 2
    assert problem in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert cli(["report", "--runs", str(tmp_path / "empty"), "--out", str(tmp_path / "r")]) == 2
    assert "no summary.json" in capsys.readouterr().err
