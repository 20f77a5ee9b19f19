"""Quantised weights on the torch path: `--quant bnb-int8 | bnb-nf4 | torch-int8` quantises the language model's
linear layers (on CPU), keeps embeddings, lm_head and the vision encoder, and the loop still runs."""

import json
import sys

import pytest
import torch
from conftest import random_image

from edgevr.backbones import load_backbone
from edgevr.cli import main
from edgevr.errors import EdgevrError
from edgevr.reasoner import resolve_reasoner
from edgevr.runtime import Engine


def _first_logits_error(bb) -> float:
    """Relative error of the loop's first logits on bb against fp32 tiny-qwen2.5-vl (same reasoner, image, prompt)."""
    ref_bb = load_backbone("tiny-qwen2.5-vl")
    img = random_image(0)
    got, ref = (Engine(b, resolve_reasoner("random:0", b), keep_logits=True).answer(img, "Where to?",
                                                                                   max_new_tokens=3)
                for b in (bb, ref_bb))
    return float((got.logits[0] - ref.logits[0]).norm() / ref.logits[0].norm())


@pytest.mark.parametrize("quant", ["bnb-int8", "bnb-nf4"])
def test_bnb_quantises_the_language_model_and_the_loop_runs(quant):
    import bitsandbytes as bnb

    bb = load_backbone("tiny-qwen2.5-vl", quant=quant)
    kind = bnb.nn.Linear8bitLt if quant == "bnb-int8" else bnb.nn.Linear4bit
    lm_linears = [m for m in bb.lm.modules() if isinstance(m, (torch.nn.Linear, kind))]
    assert lm_linears and all(isinstance(m, kind) for m in lm_linears)
    assert type(bb.model.lm_head) is torch.nn.Linear
    assert not any(isinstance(m, kind) for m in bb.model.model.visual.modules())
    assert bb.model.edgevr_quant == dict(method=quant, layers=14)
    rel = _first_logits_error(bb)
    assert 1e-6 < rel < (0.05 if quant == "bnb-int8" else 0.4)


def test_cli_run_with_bnb(tmp_path, capsys):
    frame = tmp_path / "f.png"
    random_image(0).save(frame)
    assert main(["run", "--model", "tiny-gemma3", "--quant", "bnb-nf4", "--image", str(frame), "--prompt", "Who?",
                 "--max-new-tokens", "2", "--json"]) == 0
    assert len(json.loads(capsys.readouterr().out)["tokens"]) >= 1


def test_missing_bitsandbytes_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "bitsandbytes", None)
    with pytest.raises(EdgevrError, match=r"pip install 'edgevr\[quant\]'"):
        load_backbone("tiny-gemma3", quant="bnb-int8")


def test_torch_int8_quantises_the_language_model_and_the_loop_runs():
    from torch.ao.nn.quantized.dynamic import Linear as DynamicQuantizedLinear

    bb = load_backbone("tiny-qwen2.5-vl", quant="torch-int8")
    assert any(isinstance(m, DynamicQuantizedLinear) for m in bb.lm.modules())
    assert not any(type(m) is torch.nn.Linear for m in bb.lm.modules())
    assert type(bb.model.lm_head) is torch.nn.Linear
    assert not any(isinstance(m, DynamicQuantizedLinear) for m in bb.model.model.visual.modules())
    assert bb.model.edgevr_quant == dict(method="torch-int8", layers=14)
    rel = _first_logits_error(bb)
    assert 1e-6 < rel < 0.05


def test_torch_int8_needs_fp32_weights():
    with pytest.raises(EdgevrError, match="--dtype fp32"):
        load_backbone("tiny-qwen2.5-vl", dtype="bf16", quant="torch-int8")
