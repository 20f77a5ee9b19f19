"""edgevr.deploy: torch-free, and every host-side piece equal to what transformers / edgevr's torch code does:
image preprocessing, the vision tower's index tensors, M-RoPE positions, Gemma's masks, the two-pass token
sequence. Artifacts are checked on load."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import TINY, random_image
from export_fixtures import artifact, models
from PIL import Image

from edgevr.cli import main
from edgevr.deploy import DeployEngine, load_manifest
from edgevr.deploy.preprocess import build_processor, vision_positions, window_index, window_layout
from edgevr.deploy.text import Text
from edgevr.errors import EdgevrError
from edgevr.export import sequence_section
from edgevr.sequence import build_plan

ROOT = Path(__file__).resolve().parents[1]


def images():
    rgba = np.random.RandomState(5).randint(0, 255, (40, 70, 4), dtype=np.uint8)
    return [random_image(0, (120, 90)), random_image(1, (33, 77)), random_image(2, (400, 300)),
            Image.fromarray(rgba, "RGBA"), random_image(3, (90, 60)).convert("L"),
            random_image(4, (50, 50)).convert("P")]


@pytest.mark.parametrize("name", TINY)
def test_preprocessing_equals_the_transformers_processor(name):
    bb, _, _ = models(name)
    proc = build_processor(bb.preprocess_section())
    for img in images():
        px, im = proc(img), bb.preprocess(img)
        ref = im.tensors["pixel_values"].numpy()
        assert px.feeds["pixel_values"].shape == ref.shape and np.array_equal(px.feeds["pixel_values"], ref)
        assert (px.n_tokens, px.n_patches) == (im.n_tokens, im.n_patches)
        if "image_grid_thw" in im.tensors:
            assert list(px.grid) == im.tensors["image_grid_thw"][0].tolist()
        pt, ps = proc.patch_map(px)
        rt, rs = bb.patch_map(im)
        assert np.array_equal(pt, rt.numpy()) and np.array_equal(ps, rs.numpy())


def test_vision_index_tensors_equal_transformers():
    from transformers.vision_utils import get_vision_position_ids, get_vision_window_index

    for gh, gw in [(8, 6), (4, 14), (16, 16), (26, 46), (2, 2)]:
        grid = torch.tensor([[1, gh, gw]])
        assert np.array_equal(vision_positions(gh, gw, 2), get_vision_position_ids(grid, 2).numpy())
        for window, patch in [(56, 14), (112, 14)]:
            ref_idx, cu = get_vision_window_index(grid, 2, window, patch)
            order, seg = window_index(gh, gw, 2, window, patch)
            assert np.array_equal(order, ref_idx.numpy())
            ref_seg = np.searchsorted(cu.numpy()[1:-1], np.arange(gh * gw), side="right")
            assert np.array_equal(seg[:, None] == seg[None, :], ref_seg[:, None] == ref_seg[None, :])
            gather, valid, scatter = window_layout(seg)  # the padded windows hold exactly the segments
            slot_window = np.repeat(np.arange(len(gather)), gather.shape[1])[scatter]
            assert np.array_equal(gather.reshape(-1)[scatter], np.arange(gh * gw)) and valid.sum() == gh * gw
            assert np.array_equal(slot_window[:, None] == slot_window[None, :], ref_seg[:, None] == ref_seg[None, :])


@pytest.mark.parametrize("name", TINY)
def test_token_sequence_equals_build_plan(name):
    bb, _, _ = models(name)
    text = Text(bb.tokenizer.backend_tokenizer.to_str(), bb.tokenizer.chat_template, sequence_section(bb))
    im = bb.preprocess(random_image(0))
    for order in ("image_first", "prompt_first"):
        for ablation in (None, "duplicate_image", "no_original"):
            for baseline in (False, True):
                for prompt in ("What is in front of the robot?", "  ünïcode & <tags>\n two lines  "):
                    ref = build_plan(bb, prompt, im, order=order, ablation=ablation, baseline=baseline)
                    got = text.plan(prompt, im.n_tokens, order=order, ablation=ablation, baseline=baseline)
                    assert (got.pass1_ids, got.pass2_ids, got.pass2_images, got.needs_reasoner, got.prefix_reuse) \
                        == (ref.pass1_ids, ref.pass2_ids, ref.pass2_images, ref.needs_reasoner, ref.prefix_reuse)
    ids = list(range(0, len(bb.tokenizer), 3))
    assert text.decode(ids) == bb.tokenizer.decode(ids, skip_special_tokens=True).strip()
    with pytest.raises(EdgevrError, match="empty"):
        text.plan("  ", im.n_tokens)


NO_TORCH = r"""
import importlib.abc, json, sys
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("torch", "transformers", "safetensors"):
            raise ImportError(f"{name} is blocked in this test")
sys.meta_path.insert(0, Block())
import numpy as np
from PIL import Image
from edgevr.deploy import DeployEngine
img = Image.fromarray(np.random.RandomState(0).randint(0, 255, (90, 120, 3), dtype=np.uint8))
out = {}
for art in sys.argv[1:]:
    eng = DeployEngine(art)
    out[art] = {m: eng.answer(img, "Where should the robot go?", mode=m, max_new_tokens=5).tokens
                for m in ("baseline", "loop", "adaptive")}
loaded = sorted(k for k in sys.modules if k.split(".")[0] in ("torch", "transformers"))
print(json.dumps(dict(tokens=out, loaded=loaded)))
"""


def test_deploy_runs_end_to_end_with_torch_and_transformers_unimportable():
    arts = [str(artifact(n)) for n in TINY]
    r = subprocess.run([sys.executable, "-c", NO_TORCH, *arts], capture_output=True, text=True, timeout=120,
                       cwd=ROOT, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert r.returncode == 0, r.stderr[-3000:]
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert got["loaded"] == []
    img = random_image(0, (120, 90))
    for name, art in zip(TINY, arts):
        _, _, eng = models(name)
        for mode in ("baseline", "loop", "adaptive"):
            assert got["tokens"][art][mode] == eng.answer(img, "Where should the robot go?", mode=mode,
                                                          max_new_tokens=5).tokens


@pytest.fixture
def copied(tmp_path):
    dst = tmp_path / "art"
    shutil.copytree(artifact("tiny-qwen2.5-vl"), dst)
    return dst


def _edit_manifest(art, fn):
    """Edit the manifest and its digest (manifest.sha256), as a re-export would: the checks behind it run."""
    from edgevr.deploy.artifact import manifest_digest

    m = json.loads((art / "manifest.json").read_text())
    fn(m)
    (art / "manifest.json").write_text(json.dumps(m))
    (art / "manifest.sha256").write_text(manifest_digest(m) + "\n")


def test_a_tampered_artifact_is_rejected(copied):
    DeployEngine(copied)  # intact: loads
    data = bytearray((copied / "decoder.onnx").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (copied / "decoder.onnx").write_bytes(bytes(data))
    with pytest.raises(EdgevrError, match="decoder.onnx does not match its sha256"):
        DeployEngine(copied)


@pytest.mark.parametrize("breakage, message", [
    (lambda a: _edit_manifest(a, lambda m: m.update(version=99)), "manifest version 99 is not supported"),
    (lambda a: _edit_manifest(a, lambda m: m["backbone"].pop("bidirectional_images")),
     "backbone.bidirectional_images is missing"),
    (lambda a: _edit_manifest(a, lambda m: (m["backbone"].update(llm_width=128), m["reasoner"].update(llm_width=128))),
     "do not match the manifest"),
    (lambda a: (a / "tokenizer.json").unlink(), "tokenizer.json is missing"),
    (lambda a: (a / "extra.onnx").write_bytes(b"x"), "files not in the manifest: extra.onnx"),
    (lambda a: (a / "manifest.json").unlink(), "no manifest.json"),
    (lambda a: (a / "manifest.json").write_text("{"), "not valid JSON"),
])
def test_a_broken_artifact_fails_clearly(copied, breakage, message):
    breakage(copied)
    with pytest.raises(EdgevrError, match=message):
        DeployEngine(copied)


def test_backbone_mismatch_is_rejected():
    art = artifact("tiny-qwen2.5-vl")
    assert load_manifest(art, backbone="qwen2_5_vl")["backbone"]["kind"] == "qwen2_5_vl"
    with pytest.raises(EdgevrError, match="holds backbone 'qwen2_5_vl'"):
        DeployEngine(art, backbone="gemma3")


def test_the_deploy_runtime_refuses_a_video_in_one_line():
    from edgevr.sequence import Video

    eng = DeployEngine(artifact("tiny-qwen2.5-vl"))
    video = Video([random_image(i, (84, 56)) for i in range(4)])
    with pytest.raises(EdgevrError, match="the onnx backend takes no video input"):
        eng.answer(video, "What happens?", "loop", max_new_tokens=2)


def test_cli_run_with_the_onnx_backend(tmp_path, capsys):
    frame = tmp_path / "f.png"
    random_image(0, (120, 90)).save(frame)
    art = artifact("tiny-llava-ov-1.5")
    for mode in ("loop", "adaptive", "baseline"):
        rc = main(["run", "--backend", "onnx", "--artifact", str(art), "--image", str(frame), "--prompt",
                   "Where should the robot go?", "--mode", mode, "--max-new-tokens", "5", "--json"])
        assert rc == 0
        out = json.loads(capsys.readouterr().out)
        _, _, eng = models("tiny-llava-ov-1.5")
        ref = eng.answer(Image.open(frame), "Where should the robot go?", mode=mode, max_new_tokens=5)
        assert out["tokens"] == ref.tokens and out["mode"] == mode and out["skipped_pass2"] == ref.skipped_pass2
        assert "decode" in out["timings_ms"]
    assert main(["run", "--backend", "onnx", "--model", "tiny-qwen2.5-vl", "--image", str(frame), "--prompt", "hi"]) == 2
    assert "--artifact" in capsys.readouterr().err


def test_the_shipped_artifact_is_the_shipped_model():
    """The base install's int8 artifact (edgevr/models/mini-social/onnx-int8) is an export of the shipped model as
    it is now: the same reasoner weights, its gate passed, in the default pass-2 layout. Retraining the model
    without re-exporting it fails here."""
    from edgevr.cli import shipped_artifact
    from edgevr.presets import shipped_reasoner
    from edgevr.reasoner import load_reasoner

    art = shipped_artifact()
    m = load_manifest(art)
    assert m["validation"]["passed"] and m["quantization"]["llm"] == "int8" and m["pass2_layout"] == "user_turn"
    ours = {k: v.float().numpy() for k, v in load_reasoner(str(shipped_reasoner("mini-social", "image_first")))
            .weights().items()}
    with np.load(art / "reasoner.npz") as f:
        assert set(f.files) == set(ours) and all(np.array_equal(f[k], ours[k]) for k in ours)
