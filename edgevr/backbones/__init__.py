"""One adapter per backbone (base.py: the interface and what the backbones share). Adding a backbone = one
adapter module here + its preset + its tests."""

from __future__ import annotations

from edgevr.backbones.base import LORA_TARGETS, Backbone, ImageInput  # noqa: F401
from edgevr.backbones.gemma3 import Gemma3Backbone
from edgevr.backbones.llava_ov_1_5 import OneVision15Backbone
from edgevr.backbones.qwen2_5_vl import QwenBackbone

ADAPTERS = {a.kind: a for a in (QwenBackbone, Gemma3Backbone, OneVision15Backbone)}


def load_backbone(model: str, dtype: str = "fp32", seed: int = 0, quant: str = "none",
                  device: str = "cpu") -> Backbone:
    """A preset name or a local checkpoint directory."""
    import torch

    from edgevr import presets
    from edgevr.errors import EdgevrError

    if model in presets.PRESETS:
        if device == "cuda" and not torch.cuda.is_available():
            raise EdgevrError("--device cuda: no CUDA device is available to torch (is this a CPU build?)")
        m, tok, ip, kind = presets.load_preset(model, seed=seed, dtype=dtype, device=device)
    else:
        m, tok, ip, kind = presets.load_checkpoint(model, dtype=dtype)
    if quant != "none":
        from edgevr.quant import quantize_model

        m = quantize_model(m, quant)
    for p in m.parameters():
        p.requires_grad_(False)
    if device != "cpu":
        if device == "cuda" and not torch.cuda.is_available():
            raise EdgevrError("--device cuda: no CUDA device is available to torch (is this a CPU build?)")
        m = m.to(device)
    return ADAPTERS[kind](m, tok, ip, name=model)
