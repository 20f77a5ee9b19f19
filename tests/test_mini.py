"""The shipped mini-social model (edgevr/models/mini-social), its recipe (training/mini/train.py, tiny budget) and
the harder synthetic split (edgevr.synth --hard)."""

import importlib.util
import io
import json
import sys
from pathlib import Path

import pytest

from edgevr.errors import EdgevrError

ROOT = Path(__file__).resolve().parents[1]


def recipe():
    if "mini_recipe" not in sys.modules:
        spec = importlib.util.spec_from_file_location("mini_recipe", ROOT / "training" / "mini" / "train.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules["mini_recipe"] = mod
        spec.loader.exec_module(mod)
    return sys.modules["mini_recipe"]


def png(img) -> bytes:
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return buf.getvalue()


def test_hard_split_is_deterministic_harder_and_leaves_the_default_alone():
    from edgevr.synth import generate

    a, b = generate(5, 3, (128, 72), hard=True), generate(5, 3, (128, 72), hard=True)
    plain = generate(5, 3, (128, 72))
    assert [png(s.image) for s in a] == [png(s.image) for s in b]
    assert all(png(x.image) != png(y.image) for x, y in zip(a, plain))
    assert all(s.id.startswith("h3_") for s in a) and all(s.id.startswith("s3_") for s in plain)
    assert all("bystander" in s.info and "occluded" in s.info for s in a)
    assert all("bystander" not in s.info for s in plain)
    assert {s.info["label"] for s in a} == {s.label for s in a}


def test_hard_flag_of_data_synth(tmp_path, capsys):
    from edgevr.cli import main

    assert main(["data", "synth", "--out", str(tmp_path / "h"), "--n", "10", "--size", "64x36", "--hard"]) == 0
    rows = [json.loads(x) for x in (tmp_path / "h" / "train.jsonl").read_text().splitlines()]
    assert len(rows) == 8 and all(Path(r["image"]).name.startswith("h0_") for r in rows)


def test_recipe_tiny_budget_runs_resumes_and_learns(tmp_path, monkeypatch):
    r = recipe()
    out = tmp_path / "run"
    assert r.main(["--out", str(out), "--budget", "tiny", "--stop-after", "4"]) == 0
    assert json.loads((out / "stage0" / "checkpoint" / "state.json").read_text())["step"] == 4
    assert not (out / "stage0" / "model").exists() and not (out / "mini-social").exists()
    assert r.main(["--out", str(out), "--budget", "tiny", "--resume"]) == 0
    rows = [json.loads(x) for x in (out / "stage0" / "metrics.jsonl").read_text().splitlines()]
    losses = [x["loss"] for x in rows if "loss" in x]
    assert [x["step"] for x in rows if "loss" in x] == list(range(1, 9))
    assert sum(losses[-2:]) < sum(losses[:2])
    shipped = out / "mini-social"
    training = json.loads((shipped / "TRAINING.json").read_text())
    assert training["seed"] == 0 and training["stage0"]["steps"] == 8 and training["data"]["train"]["scenes"] == 12
    assert set(training["stage1"]) == {"image_first", "prompt_first"}
    # the packaged directory is a checkpoint the strict loader accepts, with the reasoners edgevr train wrote
    from edgevr.backbones import load_backbone
    from edgevr.reasoner import resolve_reasoner

    bb = load_backbone(str(shipped))
    assert resolve_reasoner(str(shipped / "reasoner"), bb, order="image_first").cfg.order == "image_first"
    assert resolve_reasoner(str(shipped / "reasoner-prompt_first"), bb, order="prompt_first").cfg.order == \
        "prompt_first"
    with pytest.raises(EdgevrError, match="is a checkpoint"):
        resolve_reasoner("auto", bb)
    # installed as the shipped model, it loads by name and `auto` is its own trained reasoner for each order
    from edgevr import presets

    monkeypatch.setattr(presets, "MODELS_DIR", out)
    bb = load_backbone("mini-social")
    assert bb.name == "mini-social" and bb.vocab == len(bb.tokenizer)
    own = resolve_reasoner("auto", bb, no_mlp=False, order="image_first")
    assert own.cfg.order == "image_first"
    assert float(own.unmerge.weight.detach().abs().sum()) > 0  # trained: not the zero-initialised unmerger
    assert resolve_reasoner("auto", bb, order="prompt_first").cfg.order == "prompt_first"
    with pytest.raises(EdgevrError, match="gated MLP"):
        resolve_reasoner("auto", bb, no_mlp=True)
    # the tokenizer is the recipe's own BPE with the Qwen special tokens and chat template
    tok = bb.tokenizer
    assert len(tok) <= r.BUDGETS["tiny"].vocab
    assert all(tok.convert_tokens_to_ids(t) == i for i, t in enumerate(
        ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>", "<|image_pad|>",
         "<|video_pad|>"]))
    assert "<|vision_start|><|image_pad|><|vision_end|>" in bb.chat_prompt([{"type": "image"}, {"type": "text",
                                                                                                   "text": "Q"}])


def test_tokenizer_is_deterministic(tmp_path):
    r = recipe()
    data = tmp_path / "data"
    r.make_data(data, r.BUDGETS["tiny"], 0)
    a = r.make_tokenizer(data, tmp_path / "a", 320)
    b = r.make_tokenizer(data, tmp_path / "b", 320)
    assert (tmp_path / "a" / "tokenizer.json").read_bytes() == (tmp_path / "b" / "tokenizer.json").read_bytes()
    assert len(a) == len(b) > 263  # merges beyond the 256 bytes and 7 special tokens


def test_missing_shipped_model_is_one_line(monkeypatch, tmp_path):
    from edgevr import presets

    monkeypatch.setattr(presets, "MODELS_DIR", tmp_path)
    with pytest.raises(EdgevrError, match="not part of this install"):
        presets.load_checkpoint("mini-social")
