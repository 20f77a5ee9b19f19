"""The artifact's native decode step (issue 30): an fp32 export says in its manifest (`native_decode`) where in
decoder.onnx.data the hand-fused kernel finds each decoder weight, and the torch-free runtime decodes on it instead
of ORT's graphs: the step graph's greedy tokens and logits (1e-4) on every tiny backbone, through forks, the frame
cache and Gemma 3's window; quantised exports keep ORT and say why; a section that does not fit its file is one
line; a first step that differs turns it off in one line; its rope is transformers' rope."""

import json
import logging
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import TINY, random_image
from export_fixtures import artifact

from edgevr.decodepack import rope_tables
from edgevr.deploy import DeployEngine
from edgevr.deploy import engine as deploy_engine
from edgevr.deploy.artifact import seal
from edgevr.engine import EngineSpec, open_engine
from edgevr.errors import EdgevrError

PROMPT = "What is in front of the robot?"


def pair(art, **kw):
    """(the engine on the native step, the same artifact on its ORT step graph)."""
    native = open_engine(EngineSpec(backend="onnx", artifact=str(art), threads=1, keep_logits=True, **kw))
    ort = open_engine(EngineSpec(backend="onnx", artifact=str(art), threads=1, keep_logits=True, **kw))
    ort.backend.drop_native()
    assert native.describe()["decode"] == "native" and ort.describe()["decode"] == "step_graph"
    return native, ort


def same_answers(a, b, img, prompt=PROMPT, mode="loop", **kw):
    ra, rb = (e.answer(img, prompt, mode=mode, max_new_tokens=12, **kw) for e in (a, b))
    assert ra.tokens == rb.tokens
    for x, y in zip(ra.logits, rb.logits):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-4, rtol=0)


@pytest.mark.parametrize("name", TINY)
def test_the_native_step_answers_as_the_step_graph(name):
    art = artifact(name)
    m = json.loads((art / "manifest.json").read_text())
    assert m["native_decode"]["file"] == "decoder.onnx.data" and m["native_decode"]["max_error"] <= 1e-4
    native, ort = pair(art)
    img = random_image(0, (120, 90))
    for mode in ("baseline", "loop"):
        same_answers(native, ort, img, mode=mode)
    # 60 forced tokens: past Gemma 3's 16-token sliding window, and past the KV buffers' first capacity
    same_answers(native, ort, img, force_tokens=list(range(40, 100)))
    assert native.backend.native_failed is None


def test_forks_and_the_frame_cache_stay_exact():
    native, ort = pair(artifact("tiny-qwen2.5-vl"), cache_mb=64)
    img = random_image(4, (120, 90))
    for prompt in (PROMPT, "Is it safe to walk to the left?", PROMPT):
        for mode in ("loop", "baseline"):
            same_answers(native, ort, img, prompt, mode)


@pytest.mark.parametrize("quant", ["int8", "int4"])
def test_quantised_artifacts_decode_on_ort_and_say_why(quant):
    m = json.loads((artifact("tiny-qwen2.5-vl", quant) / "manifest.json").read_text())
    assert m["native_decode"]["file"] is None and "fp32" in m["native_decode"]["reason"]
    assert DeployEngine(artifact("tiny-qwen2.5-vl", quant), threads=1).describe()["decode"] == "step_graph"


@pytest.mark.parametrize("name", TINY)
def test_its_rope_is_transformers_rope(name):
    """The manifest's rope tables through decodepack.rope_tables == the adapter's own rotary embedding."""
    eng = open_engine(EngineSpec(model=name, reasoner=None))
    bb = eng.bb
    rope = json.loads((artifact(name) / "manifest.json").read_text())["native_decode"]["rope"]
    for p in (0, 7, 300, 4000):
        pos = np.full((3, 1, 1) if bb.mrope else (1, 1), p, dtype=np.int64)
        want = bb.decode_rope(torch.zeros(1, 1, bb.llm_width), torch.from_numpy(pos))
        got = rope_tables(pos, rope)
        assert "full_attention" in got and set(got) <= set(want)  # the base adapter names one table twice
        for t in got:
            for g, w in zip(got[t], want[t]):
                np.testing.assert_allclose(g, w.reshape(g.shape).numpy(), atol=2e-6, rtol=0)


def _tampered(tmp_path, edit):
    art = tmp_path / "art"
    shutil.copytree(artifact("tiny-qwen2.5-vl"), art)
    m = json.loads((art / "manifest.json").read_text())
    edit(m["native_decode"])
    seal(art, m)
    return art


@pytest.mark.parametrize("edit, message", [
    (lambda s: s["arrays"]["layers.0.wq"].update(offset=10 ** 12), "arrays.layers.0.wq .* does not fit"),
    (lambda s: s["arrays"]["layers.1.wd"].update(shape=[3, 3]), "arrays.layers.1.wd has shape"),
    (lambda s: s["arrays"].pop("lm_head"), "must describe exactly the decoder's arrays"),
    (lambda s: s["spec"].update(act="relu"), "native_decode.act must be one of"),
    (lambda s: s["spec"].update(H=3), "native_decode.H must be a multiple of Hkv"),
    (lambda s: s["spec"].update(extra=1), "unknown keys extra"),
    (lambda s: s["rope"]["full_attention"].update(inv_freq=[1.0]), "inv_freq must be D/2"),
    (lambda s: s.update(file="../decoder.onnx.data"), "is not a file of the artifact"),
])
def test_a_section_that_does_not_fit_is_one_line(tmp_path, edit, message):
    with pytest.raises(EdgevrError, match=message):
        DeployEngine(_tampered(tmp_path, edit), threads=1)


def test_a_first_step_that_differs_turns_it_off_in_one_line(monkeypatch, caplog):
    native, ort = pair(artifact("tiny-qwen2.5-vl"))
    monkeypatch.setattr(deploy_engine, "NATIVE_TOL", -1.0)
    img = random_image(7, (120, 90))
    with caplog.at_level(logging.WARNING, logger="edgevr"):
        got = native.answer(img, PROMPT, max_new_tokens=8)
    lines = [r.getMessage() for r in caplog.records if "native decode step is off" in r.getMessage()]
    assert len(lines) == 1 and "differs from decoder.onnx" in lines[0]
    assert native.describe()["decode"] != "native" and any("native" in n for n in native.describe()["notes"])
    assert got.tokens == ort.answer(img, PROMPT, max_new_tokens=8).tokens


def test_the_runtime_needs_no_torch():
    art = artifact("tiny-qwen2.5-vl")
    code = ("import sys; sys.modules['torch'] = None\n"
            "from PIL import Image\n"
            "from edgevr.deploy import DeployEngine\n"
            f"e = DeployEngine({str(art)!r}, threads=1)\n"
            "r = e.answer(Image.new('RGB', (96, 64), (40, 80, 120)), 'Who waits?', max_new_tokens=4)\n"
            "print(e.describe()['decode'], len(r.tokens))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["native", "4"]


def test_export_no_native_decode(tmp_path):
    from edgevr.export import ExportConfig, export_artifact

    m = export_artifact(ExportConfig(model="tiny-qwen2.5-vl", out=str(tmp_path / "art"), fixture_tokens=4,
                                     native_decode=False), progress=False)
    assert m["native_decode"] == dict(file=None, reason="not asked for (ExportConfig.native_decode=False)")
    assert DeployEngine(tmp_path / "art", threads=1).describe()["decode"] == "step_graph"
