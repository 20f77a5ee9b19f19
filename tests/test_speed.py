"""Issue 14 items 2-4: CPU feature detection and the bf16 note, the int8 export options, the bandwidth triad, the
shape-only preset refusal on CPU, and the GPU check (bash -n and its CPU dry run)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from edgevr import hw
from edgevr.errors import EdgevrError

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from bench_int8_widths import matmul_model  # noqa: E402

CPUINFO_AVX2 = """processor\t: 0
model name\t: AMD EPYC 7B13
flags\t\t: fpu sse2 avx avx2 fma f16c
processor\t: 1
model name\t: AMD EPYC 7B13
flags\t\t: fpu sse2 avx avx2 fma f16c
"""
CPUINFO_SPR = "model name\t: Intel(R) Xeon(R) Platinum 8480+\nflags\t\t: avx2 avx512f avx512bw avx512_vnni " \
              "avx512_bf16 amx_bf16 amx_int8 amx_tile\n"


def test_cpu_info_and_bf16_note(tmp_path):
    f = tmp_path / "cpuinfo"
    f.write_text(CPUINFO_AVX2)
    info = hw.cpu_info(f)
    assert info["model"] == "AMD EPYC 7B13"
    assert info["flags"] == ["avx2", "fma", "f16c"]
    assert not hw.native_bf16(info)
    note = hw.bf16_note("cpu", "bf16", info)
    assert note is not None and "emulated" in note and "AMD EPYC 7B13" in note and "\n" not in note
    assert hw.bf16_note("cpu", "fp32", info) is None
    assert hw.bf16_note("cuda", "bf16", info) is None  # GPUs are not judged from /proc/cpuinfo
    f.write_text(CPUINFO_SPR)
    spr = hw.cpu_info(f)
    assert hw.native_bf16(spr) and hw.bf16_note("cpu", "bf16", spr) is None
    assert "amx_int8" in spr["flags"]
    missing = hw.cpu_info(tmp_path / "nope")
    assert missing["model"] == "unknown" and hw.bf16_note("cpu", "bf16", missing) is not None


def test_this_machine_cpu_info_reads():
    info = hw.cpu_info()
    if Path("/proc/cpuinfo").exists():
        assert info["model"] != "unknown" and info["all_flags"]


@pytest.mark.parametrize("wtype,zp_dtype", [("s8", np.int8), ("u8", np.uint8)])
def test_dynamic_int8_weight_type(tmp_path, wtype, zp_dtype):
    import onnx
    import onnxruntime as ort
    from onnx import numpy_helper

    from edgevr.export.config import ExportConfig
    from edgevr.export.quantize import quantize_graph, weight_bytes

    p = tmp_path / "m.onnx"
    w = matmul_model(p, 64, 48)  # the int8 width benchmark's one-MatMul graph
    quantize_graph(p, 8, ExportConfig(quant="int8", int8_method="dynamic", int8_weight_type=wtype))
    m = onnx.load(str(p))
    ops = {n.op_type for n in m.graph.node}
    assert "MatMul" not in ops and ops & {"DynamicQuantizeMatMul", "MatMulInteger"}
    wq = [numpy_helper.to_array(t) for t in m.graph.initializer if t.dims == [64, 48]]
    assert len(wq) == 1 and wq[0].dtype == zp_dtype  # the weights are stored in the requested integer type
    b = weight_bytes(p)
    assert b["quantized_ops"] == 1 and b["unquantized_matmuls"] == 0
    x = np.random.default_rng(1).standard_normal((1, 5, 64)).astype(np.float32)
    y = ort.InferenceSession(str(p), providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]
    ref = x @ w
    assert np.linalg.norm(y - ref) / np.linalg.norm(ref) < 0.05


def test_unknown_int8_weight_type_is_refused(tmp_path):
    from edgevr.export.config import ExportConfig
    from edgevr.export.quantize import quantize_graph

    p = tmp_path / "m.onnx"
    matmul_model(p, 64, 48)
    with pytest.raises(EdgevrError, match="int8 weight type"):
        quantize_graph(p, 8, ExportConfig(quant="int8", int8_method="dynamic", int8_weight_type="s4"))


def test_default_int8_export_is_the_measured_cpu_choice():
    """The default int8 export follows benchmarks/results/int8_cpu.json's pick (fastest at agreement >= 0.95,
    else the documented fallback)."""
    from edgevr.export.config import CPU_INT8_DEFAULT, ExportConfig

    from edgevr.hw import int8_weight_type

    cfg = ExportConfig(quant="int8")
    assert (cfg.int8_method, cfg.int8_weight_type) == (CPU_INT8_DEFAULT["int8_method"], int8_weight_type()[0])
    assert cfg.int8_weight_reason == int8_weight_type()[1]
    assert ExportConfig(quant="int8", int8_weight_type="u8").int8_weight_reason == ""  # chosen: no reason to give
    assert cfg.int8_accuracy_level() == CPU_INT8_DEFAULT["accuracy_level"]
    assert ExportConfig(quant="int4").int8_accuracy_level() is None  # int4 keeps ORT's default
    assert ExportConfig(quant="int8", accuracy_level=0).int8_accuracy_level() == 0


def test_stream_triad_small():
    from bench_bandwidth import stream

    r = stream(mib=8, reps=1, threads=2)
    for k in ("numpy_triad_1t_gbs", "numpy_triad_2t_gbs", "numpy_read_1t_gbs", "torch_triad_1t_gbs",
              "torch_triad_2t_gbs", "triad_1t_gbs", "triad_2t_gbs"):
        assert r[k] > 0
    for t in (1, 2):  # the floor's bandwidth at t threads is the faster of the two triads at t threads
        assert r[f"triad_{t}t_gbs"] == max(r[f"numpy_triad_{t}t_gbs"], r[f"torch_triad_{t}t_gbs"])


def test_shape_only_preset_stays_shape_only_on_cpu():
    from edgevr.backbones.load import load_preset

    with pytest.raises(EdgevrError, match="shape-only"):
        load_preset("qwen2.5-vl-7b", device="cpu")


def test_the_reduced_7b_preset_has_7b_layers_and_is_allocatable():
    """qwen2.5-vl-7b-L2V2: the public 7B shape at full width, 2 LLM layers and 2 vision blocks (one of them full
    attention), the tokenizer's vocabulary: what the int8 loop benchmark times at 7B-shaped layers on a CPU."""
    from accelerate import init_empty_weights

    from edgevr.backbones.load import build_config, build_tokenizer, model_class
    from edgevr.presets import PRESETS

    full, cut = PRESETS["qwen2.5-vl-7b"], PRESETS["qwen2.5-vl-7b-L2V2"]
    assert not cut.shape_only and full.shape_only
    tok = build_tokenizer(cut.kind)
    cfg, ref = build_config(cut, tok), build_config(full)
    for key in ("hidden_size", "intermediate_size", "num_attention_heads", "num_key_value_heads"):
        assert getattr(cfg.text_config, key) == getattr(ref.text_config, key)
    for key in ("hidden_size", "intermediate_size", "num_heads", "out_hidden_size", "window_size"):
        assert getattr(cfg.vision_config, key) == getattr(ref.vision_config, key)
    assert (cfg.text_config.num_hidden_layers, cfg.vision_config.depth) == (2, 2)
    assert cfg.vision_config.fullatt_block_indexes == [1] and cfg.text_config.vocab_size == len(tok)
    with init_empty_weights():
        n = sum(p.numel() for p in model_class(cut.kind)(cfg).parameters())
    assert 5.0e8 < n < 6.0e8  # ~2.2 GB in fp32: fits a 24 GiB box with its ONNX copies

def test_materialize_builds_on_the_requested_device_and_dtype():
    import torch

    from edgevr.backbones.load import build_config, build_tokenizer, materialize
    from edgevr.presets import PRESETS

    p = PRESETS["tiny-qwen2.5-vl"]
    cfg = build_config(p, build_tokenizer(p.kind))
    before = torch.get_default_dtype()
    m = materialize(cfg, p.kind, "cpu", "bf16")
    assert {q.dtype for q in m.parameters()} == {torch.bfloat16}
    assert torch.get_default_dtype() == before  # restored


def test_gpu_check_script_parses():
    subprocess.run(["bash", "-n", str(ROOT / "benchmarks" / "gpu_check.sh")], check=True)
    subprocess.run(["bash", "-n", str(ROOT / "benchmarks" / "fetch_gpu_wheels.sh")], check=True)


def test_gpu_check_dry_run(tmp_path):
    """Every step of the GPU check at toy size on the CPU: one merged JSON with each step's record."""
    env = dict(os.environ, EDGEVR_GPU_CHECK_DRY="1", OUT=str(tmp_path), PYTHON=sys.executable)
    r = subprocess.run(["bash", str(ROOT / "benchmarks" / "gpu_check.sh")], env=env, capture_output=True, text=True,
                       timeout=600)
    out = json.loads((tmp_path / "gpu_check_dry.json").read_text())
    assert out["dry_run"] is True and out["gpu"] == "none (dry run on CPU)"
    assert set(out["steps"]) == {"env", "build", "kernels", "bench", "graphs"}
    assert r.returncode == 0, (r.stderr[-3000:], {k: v.get("error") or (v.get("result") or {}).get("tail")
                                                  for k, v in out["steps"].items()})
    bench = out["steps"]["bench"]["result"]
    assert set(bench["modes"]) == {"baseline", "naive", "loop"}
    assert bench["table3"]["paper"]["baseline_samples_per_s"] == 4.24
    assert bench["modes"]["loop"]["samples_per_s"] > 0
    graphs = out["steps"]["graphs"]["result"]
    assert graphs["static_equals_dynamic"] is True  # the static-cache decode gives the dynamic cache's tokens
    assert graphs["graph_step_logits_finite"] is True and graphs["cuda_graph"].startswith("skipped")
    assert out["steps"]["kernels"]["result"]["parity_ok"] is True
    env_step = out["steps"]["env"]["result"]
    assert "transformers" in env_step["modules"] and isinstance(env_step["missing"], list)


def test_kv_cache_equals_dynamic_cache_through_growth_fork_and_crop(monkeypatch):
    """The torch runtime's preallocated KV cache gives transformers' DynamicCache's states, column for column,
    across buffer growth, forks (the frame cache's copies) and crops, and writes new tokens in place."""
    import copy

    import torch
    from transformers import DynamicCache

    from edgevr import runtime
    from edgevr.backbones import load_backbone

    monkeypatch.setattr(runtime, "KV_HEADROOM", 1)  # grow on almost every step
    bb = load_backbone("tiny-qwen2.5-vl")
    g = torch.Generator().manual_seed(0)
    x = torch.randn(1, 9, bb.llm_width, generator=g)

    def pos(a, b):
        return torch.arange(a, b)[None, None].expand(3, 1, b - a)

    def run(cache, start, stop):
        out = bb.lm(inputs_embeds=x[:, start:stop], position_ids=pos(start, stop), cache=cache, use_cache=True)
        return out.last_hidden_state

    with torch.no_grad():
        ref, got = DynamicCache(), runtime.KVCache()
        torch.testing.assert_close(run(got, 0, 4), run(ref, 0, 4), rtol=0, atol=1e-6)
        ref_fork, got_fork = copy.deepcopy(ref), copy.deepcopy(got)
        for t in range(4, 9):
            torch.testing.assert_close(run(got, t, t + 1), run(ref, t, t + 1), rtol=0, atol=1e-6)
        layer = got.layers[0]
        assert layer._k.shape[-2] > layer.get_seq_length() == 9  # spare columns: the next token is written in place
        buf = layer._k.data_ptr()
        torch.testing.assert_close(run(got_fork, 4, 6), run(ref_fork, 4, 6), rtol=0, atol=1e-6)  # forks independent
        assert got_fork.get_seq_length() == 6 and got.get_seq_length() == 9
        got.crop(-3), ref.crop(-3)
        torch.testing.assert_close(run(got, 6, 7), run(ref, 6, 7), rtol=0, atol=1e-6)
        assert layer._k.data_ptr() == buf
        for a, b in zip(got.layers, ref.layers):
            assert torch.equal(a.keys, b.keys) and torch.equal(a.values, b.values)


# --- the int8 scheme follows the CPU's features -------------------------------------------------------------------
def _cpu(*flags):
    return dict(model="a CPU", flags=list(flags), all_flags=set(flags))


@pytest.mark.parametrize("flags,want", [(("avx2", "fma"), "u8"), (("avx2", "avx512f", "avx512bw"), "u8"),
                                        (("avx2", "avx512f", "avx512_vnni"), "s8"), (("avx2", "avx_vnni"), "s8"),
                                        (("avx2", "amx_int8", "amx_tile"), "s8")])
def test_the_dynamic_int8_weight_type_is_s8_only_where_the_cpu_has_int8_dot_products(flags, want):
    from edgevr.hw import int8_weight_type

    got, why = int8_weight_type(_cpu(*flags))
    assert got == want and why.startswith(f"{want} weights")


def test_an_artifact_of_the_wrong_weight_type_for_this_cpu_gets_one_note():
    from edgevr.deploy.engine import artifact_notes

    def manifest(wtype, method="dynamic", llm="int8"):
        return dict(quantization=dict(llm=llm, vision="int8", int8_method=method, int8_weight_type=wtype))

    avx2, vnni = _cpu("avx2", "fma"), _cpu("avx2", "avx512_vnni")
    [(saturates, changes)] = artifact_notes(manifest("s8"), avx2)
    assert changes and "saturate" in saturates and "--int8-weight-type u8" in saturates
    [(slower, changes)] = artifact_notes(manifest("u8"), vnni)  # a speed hint: describe() only, no stderr line
    assert not changes and "--int8-weight-type s8" in slower and "\n" not in slower
    assert artifact_notes(manifest("u8"), avx2) == [] and artifact_notes(manifest("s8"), vnni) == []
    assert artifact_notes(manifest("s8", method="nbits"), avx2) == []  # MatMulNBits: no such products
    assert artifact_notes(dict(quantization=dict(llm="none", vision="none")), avx2) == []


def test_the_width_sweep_reports_each_variant_against_fp32_with_the_cpu_features(tmp_path):
    import importlib.util
    import json
    from pathlib import Path

    from edgevr.hw import int8_weight_type

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_int8_widths.py"
    spec = importlib.util.spec_from_file_location("bench_int8_widths", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--shapes", "small", "--rows", "1,8", "--reps", "2", "--threads", "1", "--tag", "t",
                     "--out", str(tmp_path)]) == 0
    r = json.loads((tmp_path / "int8_widths_t.json").read_text())
    assert r["cpu_features"] and r["int8_pick"]["weight_type"] == int8_weight_type()[0]
    assert [(x["K"], x["N"], x["M"]) for x in r["results"]] == [(512, 1408, 1), (512, 1408, 8)]
    for row in r["results"]:
        v = row["variants"]
        assert v["fp32"]["rel_err_vs_fp64"] < 1e-5 < v["int8-u8"]["rel_err_vs_fp64"] < 0.05
        assert v["int8-s8"]["x_fp32"] > 0 and "x_fp32" not in v["fp32"]
    assert "| small | 512x1408 | 8 |" in (tmp_path / "int8_widths_t.md").read_text()
