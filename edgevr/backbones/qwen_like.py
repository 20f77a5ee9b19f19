"""What Qwen2.5-VL and LLaVA-OneVision-1.5 share: flattened patches in 2x2-merge order, one LLM token per 4
patches, `image_grid_thw`, and a vision tower the exporter rewrites for any grid."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from PIL import Image

from dataclasses import dataclass

from edgevr import index
from edgevr.backbones.base import Backbone, ImageInput
from edgevr.sequence import Video

QWEN_TEMPLATE = (
    "{% for message in messages %}{% if loop.first and message['role'] != 'system' %}"
    "<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n{% endif %}"
    "<|im_start|>{{ message['role'] }}\n{% if message['content'] is string %}{{ message['content'] }}"
    "{% else %}{% for content in message['content'] %}{% if content['type'] == 'image' %}"
    "<|vision_start|><|image_pad|><|vision_end|>{% elif content['type'] == 'text' %}{{ content['text'] }}"
    "{% endif %}{% endfor %}{% endif %}<|im_end|>\n{% endfor %}"
    "{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)
QWEN_SPECIALS = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>",
                 "<|image_pad|>", "<|video_pad|>"]

VISION_DYNAMIC = {"pixel_values": {0: "patches"}, "hint": {0: "patches"}, "vision_pos": {0: "patches"},
                  "window_index": {0: "tokens"}, "reverse_index": {0: "tokens"},
                  "window_gather": {0: "windows", 1: "window_len"}, "window_valid": {0: "windows", 1: "window_len"},
                  "window_scatter": {0: "patches"}, "image_embeds": {0: "tokens"}}


@dataclass
class VideoInput(ImageInput):
    """A preprocessed edgevr.sequence.Video: one span, grid (ceil(T/2), h, w), patches in the video processor's
    order (temporal patch, then 2x2 merge blocks), so token k is patches 4k..4k+3 as for an image."""

    frames: int = 0
    second_per_grid_t: float = 1.0
    is_video = True


class QwenLikeBackbone(Backbone):
    placeholder = "<|vision_start|><|image_pad|><|vision_end|>"
    slots = 4
    chat_template, specials = QWEN_TEMPLATE, QWEN_SPECIALS
    temporal_patch_size = 2  # the image processor's default

    @classmethod
    def build_tokenizer(cls):
        from transformers import PreTrainedTokenizerFast

        return PreTrainedTokenizerFast(tokenizer_object=cls.byte_tokenizer(), eos_token="<|im_end|>",
                                       pad_token="<|endoftext|>", chat_template=QWEN_TEMPLATE)

    @classmethod
    def build_image_processor(cls, settings):
        from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

        return Qwen2VLImageProcessorPil(min_pixels=settings.get("min_pixels", 56 * 56),
                                        max_pixels=settings.get("max_pixels", 28 * 28 * 1280), patch_size=14,
                                        temporal_patch_size=settings.get("temporal_patch_size", 2), merge_size=2)

    @classmethod
    def image_settings(cls, pc):
        size = pc.get("size", {})
        return dict(min_pixels=pc.get("min_pixels", size.get("shortest_edge", 56 * 56)),
                    max_pixels=pc.get("max_pixels", size.get("longest_edge", 28 * 28 * 1280)),
                    temporal_patch_size=pc.get("temporal_patch_size", cls.temporal_patch_size))

    @classmethod
    def build_config(cls, text, vision, extra, ids=None):
        import transformers

        if ids:
            extra = dict(extra, image_token_id=ids("<|image_pad|>"), video_token_id=ids("<|video_pad|>"),
                         vision_start_token_id=ids("<|vision_start|>"), vision_end_token_id=ids("<|vision_end|>"))
            text.update(bos_token_id=ids("<|endoftext|>"), eos_token_id=ids("<|im_end|>"),
                        pad_token_id=ids("<|endoftext|>"))
        return getattr(transformers, cls.config_class)(text_config=text, vision_config=vision, **extra)

    def image_span(self, n_tokens: int) -> str:
        return "<|vision_start|>" + "<|image_pad|>" * n_tokens + "<|vision_end|>"

    def patch_embed_module(self):
        return self.model.model.visual.patch_embed

    def preprocess(self, image: Image.Image) -> ImageInput:
        if isinstance(image, Video):
            return self.preprocess_video(image)
        t = self.image_processor(images=[image], return_tensors="pt")
        grid = tuple(int(x) for x in t["image_grid_thw"][0])
        n_patches = grid[0] * grid[1] * grid[2]
        return ImageInput(dict(t), n_patches // 4, n_patches, grid)

    def _cat(self, images: list[ImageInput]):
        pv = torch.cat([im.tensors["pixel_values"] for im in images]).to(self.device, self.model.dtype)
        return pv, torch.cat([im.tensors["image_grid_thw"] for im in images]).to(self.device)

    def encode(self, images):
        pv, grid = self._cat(images)
        return torch.cat(self.model.model.get_image_features(pv, grid, return_dict=True).pooler_output)

    def patch_map(self, image):
        return tuple(torch.from_numpy(a) for a in index.merge_patch_map(image.n_patches, 4))

    def hf_inputs(self, ids, images):
        pv, grid = self._cat(images)
        ids = ids.to(self.device)
        if getattr(images[0], "is_video", False):  # the real video inputs: <|video_pad|> spans, type 2
            video = ids == self.image_token_id
            ids = torch.where(video, int(self.config.video_token_id), ids)
            return dict(input_ids=ids, pixel_values_videos=pv, video_grid_thw=grid,
                        second_per_grid_ts=torch.tensor([im.second_per_grid_t for im in images]),
                        mm_token_type_ids=2 * video.int(), attention_mask=torch.ones_like(ids))
        return dict(input_ids=ids, pixel_values=pv, image_grid_thw=grid,
                    mm_token_type_ids=(ids == self.image_token_id).int(), attention_mask=torch.ones_like(ids))

    def _qwen_preprocess(self, window_size: int) -> dict:
        ip = self.image_processor
        return dict(kind="qwen", min_pixels=int(ip.size["shortest_edge"]), max_pixels=int(ip.size["longest_edge"]),
                    patch_size=int(ip.patch_size), temporal_patch_size=int(ip.temporal_patch_size),
                    merge_size=int(ip.merge_size), window_size=window_size, **self._common_preprocess())


def vit_attention(attn, x, cos, sin, windows=None):
    """Qwen2.5-VL / RICE vision attention on (1, P, V) for export, instead of the stock per-segment split
    (`lengths.tolist()`, untraceable): over all P patches, or with windows = (gather, valid, scatter) from
    edgevr.deploy.preprocess.window_layout, batched over the padded (n_windows, W) windows."""
    from transformers.models.qwen2_5_vl.modeling_qwen2_5_vl import apply_rotary_pos_emb_vision

    h, dim = attn.num_heads, attn.dim
    q, k, v = attn.qkv(x).reshape(-1, 3, h, dim // h).permute(1, 0, 2, 3).unbind(0)
    q, k = apply_rotary_pos_emb_vision(q, k, cos, sin)
    if windows is None:
        q, k, v = (t.transpose(0, 1)[None] for t in (q, k, v))
        o = F.scaled_dot_product_attention(q, k, v, scale=attn.scaling)
        return attn.proj(o.transpose(1, 2).reshape(1, -1, dim))
    gather, valid, scatter = windows
    q, k, v = (t[gather].transpose(1, 2) for t in (q, k, v))  # (n_windows, heads, W, head_dim)
    o = F.scaled_dot_product_attention(q, k, v, attn_mask=valid[:, None, None, :], scale=attn.scaling)
    return attn.proj(o.transpose(1, 2).reshape(-1, dim)[scatter][None])
