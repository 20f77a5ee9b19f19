"""Qwen2.5-VL: a window-attention ViT with a 2x2 merger, and M-RoPE positions in the LLM."""

from __future__ import annotations

import torch
from torch import nn

from edgevr import index
from edgevr.backbones.qwen_like import VISION_DYNAMIC, QwenLikeBackbone, VideoInput, vit_attention


class QwenBackbone(QwenLikeBackbone):
    kind = model_type = "qwen2_5_vl"
    model_class, config_class = "Qwen2_5_VLForConditionalGeneration", "Qwen2_5_VLConfig"
    mrope = True

    def positions(self, ids, mask, images):
        vc = self.config.vision_config
        intervals = [vc.tokens_per_second * im.second_per_grid_t if isinstance(im, VideoInput) else 1
                     for im in images]
        return index.mrope_positions(ids, mask, self.image_token_id, [im.grid for im in images],
                                     int(vc.spatial_merge_size), intervals)

    def preprocess_video(self, video) -> VideoInput:
        """The frames through the image processor (each resized alike; its patches repeat the frame over the
        temporal patch), then paired: temporal patch j holds frames 2j and 2j+1 (the last frame repeated for an
        odd count), as transformers' video processor lays them out."""
        ip = self.image_processor
        tp, merge = int(ip.temporal_patch_size), int(ip.merge_size)
        per = [self.image_processor(images=[f], return_tensors="pt") for f in video.frames]
        _, gh, gw = (int(x) for x in per[0]["image_grid_thw"][0])
        frames = [t["pixel_values"].reshape(gh * gw, 3, tp, -1)[:, :, 0] for t in per]  # (patches, C, ph*pw)
        frames += frames[-1:] * (-len(frames) % tp)
        gt = len(frames) // tp
        # (t, tp, patches, C, p*p) -> per temporal patch, its patches (merge order) with both frames inside
        x = torch.stack(frames).reshape(gt, tp, gh * gw, 3, -1).permute(0, 2, 3, 1, 4).reshape(gt * gh * gw, -1)
        n_patches = gt * gh * gw
        return VideoInput({"pixel_values": x.contiguous(), "image_grid_thw": torch.tensor([[gt, gh, gw]])},
                          n_patches // (merge * merge), n_patches, (gt, gh, gw), frames=len(video.frames),
                          second_per_grid_t=tp / video.fps)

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



