"""Gemma 3: SigLIP patches (B, P*P, D) row-major, average-pooled KxK into T*T tokens (one token's hint row is
replicated onto its KxK patches); image tokens attend bidirectionally within their own image, and the local
layers use a sliding window."""

from __future__ import annotations

import dataclasses
import math

import torch
from torch import nn

from edgevr import index
from edgevr.backbones.base import Backbone, ImageInput
from edgevr.sequence import Video


GEMMA_TEMPLATE = (
    "{{ bos_token }}{% for message in messages %}{% set role = 'model' if message['role'] == 'assistant' "
    "else message['role'] %}<start_of_turn>{{ role }}\n{% if message['content'] is string %}"
    "{{ message['content'] | trim }}{% else %}{% for item in message['content'] %}"
    "{% if item['type'] == 'image' %}<start_of_image>{% elif item['type'] == 'text' %}{{ item['text'] | trim }}"
    "{% endif %}{% endfor %}{% endif %}<end_of_turn>\n{% endfor %}"
    "{% if add_generation_prompt %}<start_of_turn>model\n{% endif %}"
)
GEMMA_SPECIALS = ["<pad>", "<eos>", "<bos>", "<start_of_turn>", "<end_of_turn>", "<start_of_image>",
                  "<end_of_image>", "<image_soft_token>"]




class Gemma3Backbone(Backbone):
    kind = model_type = "gemma3"
    model_class = "Gemma3ForConditionalGeneration"
    slots = 1
    bidirectional_images = True
    chat_template, specials = GEMMA_TEMPLATE, GEMMA_SPECIALS

    @classmethod
    def build_tokenizer(cls):
        from transformers import PreTrainedTokenizerFast

        return PreTrainedTokenizerFast(
            tokenizer_object=cls.byte_tokenizer(), bos_token="<bos>", eos_token="<eos>", pad_token="<pad>",
            chat_template=GEMMA_TEMPLATE,
            extra_special_tokens=dict(boi_token="<start_of_image>", eoi_token="<end_of_image>",
                                      image_token="<image_soft_token>"))

    @classmethod
    def build_image_processor(cls, settings):
        from transformers.models.gemma3.image_processing_pil_gemma3 import Gemma3ImageProcessorPil

        size = settings.get("size", 896)
        return Gemma3ImageProcessorPil(size={"height": size, "width": size}, do_pan_and_scan=False)

    @classmethod
    def image_settings(cls, pc):
        height = (pc.get("size") or {}).get("height")
        return {} if height is None else {"size": height}

    @classmethod
    def build_config(cls, text, vision, extra, ids=None):
        from transformers import Gemma3Config

        if ids:
            extra = dict(extra, image_token_id=ids("<image_soft_token>"), boi_token_id=ids("<start_of_image>"),
                         eoi_token_id=ids("<end_of_image>"))
            text.update(bos_token_id=ids("<bos>"), eos_token_id=ids("<eos>"), pad_token_id=ids("<pad>"))
        return Gemma3Config(text_config=text, vision_config=dict(vision, model_type="siglip_vision_model"), **extra)

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.placeholder = self.tokenizer.boi_token
        vc = self.config.vision_config
        self.patches_side = vc.image_size // vc.patch_size
        self.tokens_side = int(math.isqrt(self.config.mm_tokens_per_image))
        self.window = int(self.text_config.sliding_window)

    def image_span(self, n_tokens: int) -> str:
        t = self.tokenizer
        return f"\n\n{t.boi_token}{t.image_token * n_tokens}{t.eoi_token}\n\n"

    def patch_embed_module(self):
        return self.model.model.vision_tower.embeddings.patch_embedding

    # The conv's output is (B, D, P, P); flat patches are (B*P*P, D) row-major.
    def flat_patches(self, pe):
        return pe.flatten(2).transpose(1, 2).reshape(-1, pe.shape[1])

    def unflat_patches(self, flat, like):
        b, d, h, w = like.shape
        return flat.reshape(b, h * w, d).transpose(1, 2).reshape(b, d, h, w)

    def preprocess(self, image):
        if isinstance(image, Video):
            return self.preprocess_video(image)
        t = self.image_processor(images=[image], return_tensors="pt")
        p = self.patches_side
        return ImageInput({"pixel_values": t["pixel_values"]}, self.config.mm_tokens_per_image, p * p, (1, p, p))

    def encode(self, images):
        pv = torch.cat([im.tensors["pixel_values"] for im in images]).to(self.device, self.model.dtype)
        feats = self.model.model.get_image_features(pv, return_dict=True).pooler_output
        return feats.reshape(-1, feats.shape[-1])

    def patch_map(self, image):
        return tuple(torch.from_numpy(a) for a in index.pool_patch_map(self.patches_side, self.tokens_side))

    def hf_inputs(self, ids, images):
        pv = torch.cat([im.tensors["pixel_values"] for im in images]).to(self.device, self.model.dtype)
        ids = ids.to(self.device)
        return dict(input_ids=ids, pixel_values=pv, token_type_ids=(ids == self.image_token_id).long(),
                    attention_mask=torch.ones_like(ids))

    decode_norms = dict(attn_in="input_layernorm", attn_out="post_attention_layernorm",
                        mlp_in="pre_feedforward_layernorm", mlp_out="post_feedforward_layernorm")
    norm_offset = 1.0

    def decode_rope(self, x, positions):
        positions = positions.to(self.device)
        return {t: self.lm.rotary_emb(x, positions, t) for t in set(self.text_config.layer_types)}

    def attention(self, ids, mask, q_len):
        """Always our full-sequence masks (bidirectional image blocks, sliding window, padding)."""
        full, sliding = index.gemma_masks(ids, mask, q_len, self.image_token_id, self.window)
        return self._masks(full, sliding)

    def decode_attention(self, mask):
        full, sliding = index.decode_masks(mask, self.window)
        return self._masks(full, sliding)

    def _masks(self, full, sliding) -> dict:
        impl, dtype = self.lm.config._attn_implementation, self.model.dtype
        return {"full_attention": _as_mask(full, impl, dtype), "sliding_attention": _as_mask(sliding, impl, dtype)}

    def vision_graph(self):
        return GemmaVision(self), ["pixel_values", "hint"], {"image_embeds": {}}

    def preprocess_section(self):
        ip = self.image_processor
        if getattr(ip, "do_pan_and_scan", False):
            from edgevr.errors import EdgevrError

            raise EdgevrError("Gemma pan-and-scan is not supported by the deploy runtime")
        return dict(kind="gemma", size=int(ip.size["height"]), patches_side=self.patches_side,
                    tokens_side=self.tokens_side, **self._common_preprocess())

    def attention_spec(self):
        return dataclasses.replace(super().attention_spec(), sliding_window=self.window)


def _as_mask(m, attn_impl: str, dtype) -> torch.Tensor:
    m = torch.from_numpy(m)  # (B, 1, q, k) bool
    if attn_impl == "sdpa":
        return m
    return torch.zeros(m.shape, dtype=dtype).masked_fill(~m, torch.finfo(dtype).min)


class GemmaVision(nn.Module):
    """SigLIP + Gemma's projector at the fixed image size; the hint goes in through the backbone's own hook."""

    def __init__(self, bb):
        super().__init__()
        self.bb, self.model = bb, bb.model

    def forward(self, pixel_values, hint):
        with self.bb.hinted(lambda pe: pe + hint):
            feats = self.model.model.get_image_features(pixel_values, return_dict=True).pooler_output
        return feats.reshape(-1, feats.shape[-1])
