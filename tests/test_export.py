"""`edgevr export`: the artifact reproduces the torch loop (fp32 exactly, int8/int4 within the gate), the
vision graph takes any resolution, quantisation reaches the weights it should, and a failing gate leaves
nothing behind."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import TINY, random_image
from export_fixtures import artifact, models

from edgevr.cli import main
from edgevr.deploy import DeployEngine

PROMPT = "Where should the robot go?"


@pytest.mark.parametrize("name", TINY)
def test_fp32_artifact_gives_the_torch_loops_tokens(name):
    art = artifact(name)
    m = json.loads((art / "manifest.json").read_text())
    rep = m["validation"]
    assert rep["passed"] and rep["exact_tokens"] and rep["max_dlogits"] <= 1e-3
    assert rep["image_embeds_rel"] < 1e-5 and rep["reencoded_rel"] < 1e-5
    assert set(m["sha256"]) >= set(m["files"].values())
    bb, _, eng = models(name)
    dep = DeployEngine(art, keep_logits=True)
    img = random_image(7, (100, 75))
    for mode, tau in [("baseline", 0.9), ("loop", 0.9), ("adaptive", 0.0), ("adaptive", 1.0)]:
        ref = eng.answer(img, PROMPT, mode=mode, tau=tau, max_new_tokens=6)
        got = dep.answer(img, PROMPT, mode=mode, tau=tau, max_new_tokens=6)
        assert got.tokens == ref.tokens, mode
        assert got.answer == ref.answer
        assert got.skipped_pass2 == ref.skipped_pass2
        assert got.first_token_prob == pytest.approx(ref.first_token_prob, abs=1e-5)
        assert max(np.abs(g - r.numpy()).max() for g, r in zip(got.logits, ref.logits)) < 1e-4
    assert dep.answer(img, PROMPT, mode="adaptive", tau=0.0).skipped_pass2  # answered from pass 1
    stages = dep.answer(img, PROMPT, mode="loop", max_new_tokens=2).timings_ms
    assert {"vision", "pass1", "reasoner+reencode", "pass2", "decode"} <= set(stages)


def test_other_layouts_export_and_match():
    """prompt_first with no_original: pass 2 cannot reuse pass 1's cache, the runtime re-prefills."""
    art = artifact("tiny-qwen2.5-vl", order="prompt_first", ablation="no_original")
    m = json.loads((art / "manifest.json").read_text())
    assert (m["order"], m["ablation"]) == ("prompt_first", "no_original") and m["validation"]["exact_tokens"]
    _, _, eng = models("tiny-qwen2.5-vl", "prompt_first", "no_original")
    img = random_image(3, (80, 120))
    assert DeployEngine(art).answer(img, PROMPT, max_new_tokens=5).tokens == \
        eng.answer(img, PROMPT, max_new_tokens=5).tokens


def test_the_manifest_records_the_pass2_layout_and_a_run_must_match_it(capsys):
    from edgevr.deploy.artifact import artifact_layout
    from edgevr.errors import EdgevrError

    art = artifact("tiny-qwen2.5-vl", pass2_layout="suffix")
    m = json.loads((art / "manifest.json").read_text())
    assert m["pass2_layout"] == "suffix" and m["validation"]["exact_tokens"]
    assert json.loads((artifact("tiny-qwen2.5-vl") / "manifest.json").read_text())["pass2_layout"] == "user_turn"
    _, _, eng = models("tiny-qwen2.5-vl", pass2_layout="suffix")
    img = random_image(3, (80, 120))
    got = DeployEngine(art).answer(img, PROMPT, max_new_tokens=5)
    assert got.tokens == eng.answer(img, PROMPT, max_new_tokens=5).tokens
    assert DeployEngine(art, pass2_layout="suffix").pass2_layout == "suffix"
    with pytest.raises(EdgevrError, match="exported for pass-2 layout suffix, not user_turn"):
        DeployEngine(art, pass2_layout="user_turn")
    assert artifact_layout({}) == "suffix"  # a manifest from before the field: the layout it was made for
    path = art.parent / "f.png"
    img.save(path)
    rc = main(["run", "--backend", "onnx", "--artifact", str(art), "--image", str(path), "--prompt", PROMPT,
               "--pass2-layout", "user_turn"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "pass-2 layout suffix" in err[0]
    assert main(["run", "--backend", "onnx", "--artifact", str(art), "--image", str(path), "--prompt", PROMPT,
                 "--max-new-tokens", "5", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["pass2_layout"] == "suffix" and out["tokens"] == got.tokens


@pytest.mark.parametrize("quant", ["int8", "int4"])
@pytest.mark.parametrize("name", TINY)
def test_quantised_artifacts_run_within_their_thresholds(name, quant):
    art = artifact(name, quant)
    m = json.loads((art / "manifest.json").read_text())
    rep, b = m["validation"], m["quantization"]["bytes"]
    assert rep["passed"] and not rep["failures"]
    assert rep["max_rel_dlogits"] <= rep["thresholds"]["max_rel_dlogits"]
    assert rep["token_agreement"] >= rep["thresholds"]["min_agreement"]
    assert rep["max_rel_dlogits"] > 1e-5  # really quantised
    # every decoder MatMul with a weight (7 per layer + lm_head) is MatMulNBits; none left as MatMul/Gemm
    assert b["decoder"]["quantized_ops"] == 2 * 7 + 1 and b["decoder"]["unquantized_matmuls"] == 0
    # the vision encoder: int8 with the default int8 export (--vision-quant auto, the fastest measured on CPU),
    # fp32 with int4 unless --vision-quant int8
    assert (b["vision"]["quantized_ops"] > 0) == (quant == "int8")
    ratio = b["quantized_ratio_vs_fp16"]
    assert ratio <= (0.33 if quant == "int4" else 0.6)
    res = DeployEngine(art).answer(random_image(1), PROMPT, max_new_tokens=4)
    assert 1 <= len(res.tokens) <= 4 and not res.skipped_pass2


def test_dynamic_resolution_one_vision_graph_any_grid():
    for name in ("tiny-qwen2.5-vl", "tiny-llava-ov-1.5"):
        bb, reasoner, _ = models(name)
        dep = DeployEngine(artifact(name))
        grids = set()
        for i, size in enumerate([(120, 90), (200, 60), (64, 150)]):
            img = random_image(i, size)
            px, im = dep.proc(img), bb.preprocess(img)
            grids.add(px.grid)
            hint = np.random.RandomState(i).randn(px.n_patches, bb.vision_width).astype(np.float32)
            with torch.no_grad(), bb.hinted(lambda pe: pe + torch.from_numpy(hint)):
                ref = bb.encode([im]).numpy()
            got = dep.encode(px, hint)
            assert got.shape == ref.shape == (im.n_tokens, bb.llm_width)
            assert np.abs(got - ref).max() / np.abs(ref).max() < 1e-5
        assert len(grids) == 3


def test_vision_int8_and_asymmetric_int4_hqq_options(tmp_path):
    from edgevr.export import ExportConfig, export_artifact

    bb, reasoner, _ = models("tiny-gemma3")
    cfg = ExportConfig(model="tiny-gemma3", out=str(tmp_path / "a"), quant="int4", int4_sym=False, hqq=True,
                       vision_quant="int8", fixture_tokens=4)
    m = export_artifact(cfg, bb=bb, reasoner=reasoner, progress=False)
    b = m["quantization"]["bytes"]
    assert m["quantization"]["hqq"] and not m["quantization"]["symmetric"]
    assert b["vision"]["quantized_ops"] > 0 and b["decoder"]["quantized_ops"] == 15
    assert 0 < m["validation"]["image_embeds_rel"] <= 0.05


def test_fp32_gate_failure_exits_nonzero_and_leaves_no_directory(tmp_path, capsys):
    out = tmp_path / "art"
    rc = main(["export", "--model", "tiny-gemma3", "--out", str(out), "--max-dlogits", "1e-12",
               "--fixture-tokens", "2"])
    assert rc == 2
    assert "failed validation" in capsys.readouterr().err
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_quantised_gate_failure_keeps_the_report(tmp_path, capsys):
    out = tmp_path / "art"
    rc = main(["export", "--model", "tiny-gemma3", "--out", str(out), "--quant", "int8", "--max-rel-dlogits",
               "1e-9", "--fixture-tokens", "2"])
    assert rc == 2 and "outside the validation thresholds" in capsys.readouterr().err
    rep = json.loads((out / "manifest.json").read_text())["validation"]
    assert rep["passed"] is False and rep["failures"] and rep["thresholds"]["max_rel_dlogits"] == 1e-9


def test_export_refuses_to_overwrite_without_force(tmp_path, capsys):
    (tmp_path / "art").mkdir()
    assert main(["export", "--model", "tiny-gemma3", "--out", str(tmp_path / "art")]) == 2
    assert "--force" in capsys.readouterr().err


def test_export_all_int4_recipe_on_a_tiny_preset(tmp_path):
    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ, EDGEVR=f"{sys.executable} -m edgevr", PYTHONPATH=str(root))
    r = subprocess.run(["bash", str(root / "export" / "export_all_int4.sh"), str(tmp_path),
                        "tiny=tiny-qwen2.5-vl"], env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    m = json.loads((tmp_path / "tiny-int4" / "manifest.json").read_text())
    assert m["quantization"]["llm"] == "int4" and m["quantization"]["int4_block"] == 32 and m["validation"]["passed"]


def test_large_graphs_use_one_external_data_file(tmp_path, monkeypatch):
    """Real checkpoints exceed protobuf's 2 GiB: their graphs keep the weights in PATH.data, hashed like the rest."""
    from edgevr import export
    from edgevr.export import graphs

    monkeypatch.setattr(graphs, "_is_large", lambda module: True)
    bb, reasoner, _ = models("tiny-gemma3")
    m = export.export_artifact(export.ExportConfig(model="tiny-gemma3", out=str(tmp_path / "a"), quant="int4",
                                                   fixture_tokens=3), bb=bb, reasoner=reasoner, progress=False)
    names = {p.name for p in (tmp_path / "a").iterdir()}
    assert {"decoder.onnx.data", "vision.onnx.data"} <= names and not any(n.endswith(".scratch") for n in names)
    assert {"decoder.onnx.data", "vision.onnx.data"} <= set(m["sha256"])
    assert m["decode_step"]["weights"] == "decoder.onnx.data" and "decoder_step.onnx.data" not in names
    assert m["validation"]["passed"] and m["quantization"]["bytes"]["decoder"]["quantized_ops"] == 15


def test_a_models_own_gate_runs_its_scene_fixtures_and_floor(tmp_path, capsys):
    """gate.json beside a model's weights: the gate runs its synthetic-scene MCQ fixtures and its token-agreement
    floor; an artifact below the floor is refused (exit 2, report kept)."""
    from edgevr.backbones.load import load_preset

    model, tok, ip, _ = load_preset("tiny-qwen2.5-vl")
    ck = tmp_path / "ck"
    for x in (model, tok, ip):
        x.save_pretrained(ck)
    (ck / "gate.json").write_text(json.dumps({"fixtures": {"synth_seed": 700, "n": 2, "size": [96, 54]},
                                              "int8": {"min_agreement": 1.01}}))
    out = tmp_path / "art"
    rc = main(["export", "--model", str(ck), "--reasoner", "random:0", "--out", str(out), "--quant", "int8",
               "--fixture-tokens", "2"])
    assert rc == 2 and "token agreement" in capsys.readouterr().err
    rep = json.loads((out / "manifest.json").read_text())["validation"]
    assert rep["thresholds"]["min_agreement"] == 1.01 and rep["fixtures"] == 2
    assert [c["size"] for c in rep["cases"]] == [[96, 54], [96, 54]]


def test_calibrated_floor_sits_below_the_artifacts_that_keep_answers():
    from edgevr.export.gate import AGREEMENT_MARGIN, REL_MARGIN, calibrated_floor

    def row(q, agree, kept):
        return {"quant": q, "gate": {"token_agreement": agree}, "answer_agreement_with_fp32": kept}

    f = calibrated_floor({"a": row("int8", 0.97, 0.99), "b": row("int8", 0.9, 0.96), "c": row("int4", 0.8, 0.7),
                          "d": row("int4", 0.85, 0.97), "e": row("none", 1.0, 1.0)})
    assert f["int8"] == {"min_agreement": round(0.9 - AGREEMENT_MARGIN, 4), "separates": True}
    assert f["int4"]["min_agreement"] == round(0.85 - AGREEMENT_MARGIN, 4) and f["int4"]["separates"] is False
    none_kept = calibrated_floor({"c": row("int4", 0.8, 0.7)})
    assert none_kept["int4"]["min_agreement"] > 0.8 and none_kept["int4"]["separates"]
    # logits further from fp32's than the default ceiling, answers kept: the ceiling follows the kept answers only
    sharp = row("int8", 0.97, 0.99) | {"gate": {"token_agreement": 0.97, "max_rel_dlogits": 0.1}}
    lost = row("int8", 0.6, 0.5) | {"gate": {"token_agreement": 0.6, "max_rel_dlogits": 0.9}}
    assert calibrated_floor({"a": sharp, "b": lost})["int8"]["max_rel_dlogits"] == round(REL_MARGIN * 0.1, 4)
    assert "max_rel_dlogits" not in calibrated_floor({"a": row("int8", 0.97, 0.99)})["int8"]


def test_a_pass1_prompt_of_its_own_gives_the_torch_loops_tokens():
    """The mismatched-question control on an artifact: prompt_first, pass 1 parts from pass 2 before the image."""
    art = artifact("tiny-qwen2.5-vl", order="prompt_first")
    _, _, eng = models("tiny-qwen2.5-vl", "prompt_first")
    dep = DeployEngine(art, keep_logits=True)
    img, other = random_image(5, (90, 70)), "Where should the robot not go, and why?"
    ref = eng.answer(img, PROMPT, max_new_tokens=5, pass1_prompts=[other])
    got = dep.answer(img, PROMPT, max_new_tokens=5, pass1_prompts=[other])
    assert got.tokens == ref.tokens
    assert max(np.abs(g - r.numpy()).max() for g, r in zip(got.logits, ref.logits)) < 1e-4
