"""Qwen2.5-VL: a window-attention ViT with a 2x2 merger, and M-RoPE positions in the LLM."""

from __future__ import annotations

from torch import nn

from edgevr import index
from edgevr.backbones.qwen_like import VISION_DYNAMIC, QwenLikeBackbone, vit_attention


class QwenBackbone(QwenLikeBackbone):
    kind = model_type = "qwen2_5_vl"
    model_class, config_class = "Qwen2_5_VLForConditionalGeneration", "Qwen2_5_VLConfig"
    mrope = True

    def positions(self, ids, mask, images):
        merge = int(self.config.vision_config.spatial_merge_size)
        return index.mrope_positions(ids, mask, self.image_token_id, [im.grid for im in images], merge)

    def vision_graph(self):
        names = ["pixel_values", "hint", "vision_pos", "window_index", "reverse_index", "window_gather",
                 "window_valid", "window_scatter"]
        return QwenVision(self.model.model.visual), names, VISION_DYNAMIC

    def preprocess_section(self):
        return self._qwen_preprocess(int(getattr(self.config.vision_config, "window_size", 0) or 0))


class QwenVision(nn.Module):
    """Qwen2.5-VL's vision tower for one image of any grid: window order, window segments and the rotary
    positions come in as host-computed tensors (edgevr.deploy.preprocess)."""

    def __init__(self, visual):
        super().__init__()
        self.visual = visual

    def forward(self, pixel_values, hint, vision_pos, window_index, reverse_index, window_gather, window_valid,
                window_scatter):
        v = self.visual
        dim, unit = v.config.hidden_size, v.spatial_merge_unit
        x = v.patch_embed(pixel_values) + hint
        x = x.reshape(-1, unit, dim)[window_index].reshape(1, -1, dim)
        cos, sin = v.rotary_emb(x, vision_pos)
        cos, sin = (t.reshape(-1, unit, t.shape[-1])[window_index].reshape(-1, t.shape[-1]) for t in (cos, sin))
        windows = window_gather, window_valid, window_scatter
        for i, blk in enumerate(v.blocks):
            x = x + vit_attention(blk.attn, blk.norm1(x), cos, sin, None if i in v.fullatt_block_indexes else windows)
            x = x + blk.mlp(blk.norm2(x))
        m = v.merger
        return m.mlp(m.ln_q(x).reshape(1, -1, m.hidden_size))[0][reverse_index]



