"""LLaVA-OneVision-1.5: a RICE ViT (CLS token, pre-LN, full attention, 2x2 merger) and a Qwen3 LLM, which
transformers feeds 1-D positions (not M-RoPE)."""

from __future__ import annotations

import torch
from torch import nn

from edgevr.backbones.qwen_like import VISION_DYNAMIC, QwenLikeBackbone, vit_attention


class OneVision15Backbone(QwenLikeBackbone):
    kind, model_type = "llava_ov_1_5", "llava_onevision1_5"
    model_class, config_class = "LlavaOnevision15ForConditionalGeneration", "LlavaOnevision15Config"
    temporal_patch_size = 1

    def vision_graph(self):
        names = ["pixel_values", "hint", "vision_pos"]
        dynamic = {k: v for k, v in VISION_DYNAMIC.items() if k in names or k == "image_embeds"}
        return OneVision15Vision(self.model.model.visual), names, dynamic

    def preprocess_section(self):
        return self._qwen_preprocess(0)


class OneVision15Vision(nn.Module):
    """LLaVA-OneVision-1.5's RICE ViT for one image of any grid: CLS prepended, full attention."""

    def __init__(self, visual):
        super().__init__()
        self.visual = visual

    def forward(self, pixel_values, hint, vision_pos):
        v = self.visual
        x = v.patch_embed(pixel_values) + hint
        cos, sin = v.rotary_emb(x, vision_pos)
        cls = v.cls_embeddings
        freqs = torch.cat((cls.class_pos_emb, cls.class_pos_emb), dim=-1).to(cos.dtype)
        x = torch.cat([cls.class_embedding[None].to(x.dtype), x])
        cos, sin = torch.cat([freqs.cos(), cos]), torch.cat([freqs.sin(), sin])
        x = v.pre_layernorm(x)[None]
        for blk in v.blocks:
            x = x + vit_attention(blk.attn, blk.norm1(x), cos, sin)
            x = x + blk.mlp(blk.norm2(x))
        m = v.merger
        x = m.norm(x[:, 1:]).reshape(1, -1, m.hidden_size)
        return m.linear_fc2(m.act_fn(m.linear_fc1(x)))[0]
