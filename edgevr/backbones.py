"""One adapter interface over the three backbones: preprocessing, the image-token layout, the hint hook at
the patch-embedding output, the patch unmerge map, positions, masks and the bare LLM forward."""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass

import torch
from PIL import Image

from edgevr.errors import EdgevrError


LORA_TARGETS = r".*language_model.*\.(q_proj|k_proj|v_proj|o_proj|gate_proj|up_proj|down_proj)$"


@dataclass
class ImageInput:
    """One preprocessed image: the model's tensors for it and how many LLM tokens it becomes."""

    tensors: dict  # pixel_values (+ image_grid_thw for Qwen / OV-1.5)
    n_tokens: int
    n_patches: int


class Backbone:
    """Shared behaviour; subclasses fill in what differs per architecture."""

    kind: str
    slots: int  # unmerger outputs per LLM token (patches per token for a reshape, 1 for a replicate)

    def __init__(self, model, tokenizer, image_processor, name: str = ""):
        self.model, self.tokenizer, self.image_processor, self.name = model, tokenizer, image_processor, name
        self.config = model.config
        self.text_config = model.config.get_text_config()
        self.image_token_id = int(model.config.image_token_id)
        self.llm_width = int(self.text_config.hidden_size)
        self.peft_model = None  # set by add_lora
        self._hint_fn = None
        self.patch_embed_module().register_forward_hook(self._patch_embed_hook)
        eos = model.generation_config.eos_token_id
        self.eos_ids = set([eos] if isinstance(eos, int) else (eos or []))
        if tokenizer.eos_token_id is not None:
            self.eos_ids.add(int(tokenizer.eos_token_id))

    # --- the hint hook -------------------------------------------------------------------------------------
    def _patch_embed_hook(self, module, args, output):
        if self._hint_fn is None:
            return None
        flat = self.flat_patches(output)
        return self.unflat_patches(self._hint_fn(flat), output)

    @contextlib.contextmanager
    def hinted(self, fn):
        """Within the block, every patch-embedding output `pe` (flat: all patches, vision width) becomes fn(pe)."""
        self._hint_fn = fn
        try:
            yield
        finally:
            self._hint_fn = None

    def flat_patches(self, pe: torch.Tensor) -> torch.Tensor:
        return pe

    def unflat_patches(self, flat: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        return flat

    # --- LoRA ----------------------------------------------------------------------------------------------
    def add_lora(self, rank: int = 8, alpha: int = 32, dropout: float = 0.05, path: str | None = None):
        """peft LoRA on every linear layer of the language model (or load a saved adapter from `path`)."""
        from peft import LoraConfig, PeftModel, get_peft_model

        if path is not None:
            self.peft_model = PeftModel.from_pretrained(self.model, path, is_trainable=False)
        else:
            cfg = LoraConfig(r=rank, lora_alpha=alpha, lora_dropout=dropout, target_modules=LORA_TARGETS)
            self.peft_model = get_peft_model(self.model, cfg)
        self.peft_model.eval()  # new LoRA modules start in train mode: no dropout unless a trainer asks
        return self.peft_model

    def lora_parameters(self):
        return [p for n, p in self.model.named_parameters() if "lora_" in n]

    @contextlib.contextmanager
    def lora(self, on: bool):
        """LoRA adapters on (pass 1) or off (pass 2); a no-op without adapters."""
        if self.peft_model is None or on:
            yield
        else:
            with self.peft_model.disable_adapter():
                yield

    # --- text ------------------------------------------------------------------------------------------------
    def chat_prompt(self, content: list[dict]) -> str:
        msgs = [{"role": "user", "content": content}]
        return self.tokenizer.apply_chat_template(msgs, add_generation_prompt=True, tokenize=False)

    @property
    def max_positions(self) -> int | None:
        return getattr(self.text_config, "max_position_embeddings", None)

    def encode_text(self, text: str) -> list[int]:
        return self.tokenizer(text, add_special_tokens=False)["input_ids"]

    # --- vision ------------------------------------------------------------------------------------------------
    @property
    def vision_width(self) -> int:
        return int(self.config.vision_config.hidden_size)

    def preprocess(self, image: Image.Image) -> ImageInput:
        raise NotImplementedError

    def encode(self, images: list[ImageInput]) -> torch.Tensor:
        """Image embeddings at LLM width, all images' tokens concatenated: (sum n_tokens, d)."""
        raise NotImplementedError

    def patch_map(self, image: ImageInput) -> tuple[torch.Tensor, torch.Tensor]:
        """(patch_token, patch_slot), each (n_patches,): patch p takes slot s of LLM image token t."""
        raise NotImplementedError

    # --- LLM ---------------------------------------------------------------------------------------------------
    @property
    def lm(self):
        return self.model.model.language_model

    @property
    def device(self) -> torch.device:
        return self.model.get_input_embeddings().weight.device

    def embed(self, ids: torch.Tensor, image_embeds: torch.Tensor | None) -> torch.Tensor:
        """Token embeddings with the image embeddings scattered into the image-token positions, in order."""
        ids = ids.to(self.device)
        safe = ids.clamp(max=self.model.get_input_embeddings().num_embeddings - 1)
        x = self.model.get_input_embeddings()(safe)
        if image_embeds is not None:
            mask = (ids == self.image_token_id).unsqueeze(-1)
            x = x.masked_scatter(mask, image_embeds.to(x.dtype))
        return x

    def positions(self, ids: torch.Tensor, grids: list[ImageInput], attention_mask=None) -> torch.Tensor:
        """Position ids for whole sequences (B, L), or (3, B, L) for M-RoPE."""
        if attention_mask is None:
            return torch.arange(ids.shape[1]).unsqueeze(0).expand(ids.shape[0], -1)
        return (attention_mask.long().cumsum(-1) - 1).clamp(min=0)

    def masks(self, ids: torch.Tensor, attention_mask: torch.Tensor | None, cache, q_len: int):
        """Attention mask argument for the LLM for the last q_len tokens of ids (None = plain causal)."""
        return attention_mask

    def llm(self, embeds, positions, attention_mask, cache=None, use_cache=False):
        positions = positions.to(self.device)
        if isinstance(attention_mask, dict):
            attention_mask = {k: v.to(self.device) for k, v in attention_mask.items()}
        elif attention_mask is not None:
            attention_mask = attention_mask.to(self.device)
        out = self.lm(inputs_embeds=embeds, position_ids=positions, attention_mask=attention_mask, cache=cache,
                      use_cache=use_cache, return_dict=True)
        return out.last_hidden_state, out.cache if use_cache else None

    def logits(self, hidden: torch.Tensor) -> torch.Tensor:
        logits = self.model.lm_head(hidden)
        cap = getattr(self.text_config, "final_logit_softcapping", None)
        if cap:
            logits = torch.tanh(logits / cap) * cap
        return logits

    def hf_inputs(self, ids: torch.Tensor, images: list[ImageInput]) -> dict:
        """Keyword arguments for the transformers model's own forward / generate (the reference path)."""
        raise NotImplementedError


class QwenLikeBackbone(Backbone):
    """Qwen2.5-VL and LLaVA-OneVision-1.5: flattened patches in 2x2-merge order, one token per 4 patches."""

    placeholder = "<|vision_start|><|image_pad|><|vision_end|>"
    slots = 4

    def image_span(self, n_tokens: int) -> str:
        return "<|vision_start|>" + "<|image_pad|>" * n_tokens + "<|vision_end|>"

    def patch_embed_module(self):
        return self.model.model.visual.patch_embed

    def preprocess(self, image: Image.Image) -> ImageInput:
        t = self.image_processor(images=[image], return_tensors="pt")
        n_patches = int(t["image_grid_thw"].prod())
        return ImageInput(dict(t), n_patches // 4, n_patches)

    def _cat(self, images: list[ImageInput]):
        pv = torch.cat([im.tensors["pixel_values"] for im in images]).to(self.device, self.model.dtype)
        return pv, torch.cat([im.tensors["image_grid_thw"] for im in images]).to(self.device)

    def encode(self, images):
        pv, grid = self._cat(images)
        return torch.cat(self.model.model.get_image_features(pv, grid, return_dict=True).pooler_output)

    def patch_map(self, image):
        p = torch.arange(image.n_patches)
        return p // 4, p % 4

    def hf_inputs(self, ids, images):
        pv, grid = self._cat(images)
        ids = ids.to(self.device)
        return dict(input_ids=ids, pixel_values=pv, image_grid_thw=grid,
                    mm_token_type_ids=(ids == self.image_token_id).int(), attention_mask=torch.ones_like(ids))


class QwenBackbone(QwenLikeBackbone):
    kind = "qwen2_5_vl"

    def positions(self, ids, images, attention_mask=None):
        if not images:
            return super().positions(ids, images, attention_mask).unsqueeze(0).expand(3, -1, -1)
        grid = torch.cat([im.tensors["image_grid_thw"] for im in images])
        pos, _ = self.model.model.get_rope_index(ids, mm_token_type_ids=(ids == self.image_token_id).int(),
                                                 image_grid_thw=grid, attention_mask=attention_mask)
        return pos


class OneVision15Backbone(QwenLikeBackbone):
    """RICE ViT + Qwen3: the LLM uses 1-D positions (transformers' LlavaOnevision15Model does)."""

    kind = "llava_ov_1_5"


class Gemma3Backbone(Backbone):
    """SigLIP patches (B, P*P, D) row-major, average-pooled KxK into T*T tokens; one token's hint row is
    replicated onto its KxK patches. Image tokens attend bidirectionally within their own image."""

    kind = "gemma3"
    slots = 1

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.placeholder = self.tokenizer.boi_token
        vc = self.config.vision_config
        self.patches_side = vc.image_size // vc.patch_size
        self.tokens_side = int(math.isqrt(self.config.mm_tokens_per_image))
        self.k = self.patches_side // self.tokens_side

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
        t = self.image_processor(images=[image], return_tensors="pt")
        return ImageInput({"pixel_values": t["pixel_values"]}, self.config.mm_tokens_per_image,
                          self.patches_side ** 2)

    def encode(self, images):
        pv = torch.cat([im.tensors["pixel_values"] for im in images]).to(self.device, self.model.dtype)
        feats = self.model.model.get_image_features(pv, return_dict=True).pooler_output
        return feats.reshape(-1, feats.shape[-1])

    def patch_map(self, image):
        i, j = torch.meshgrid(torch.arange(self.patches_side), torch.arange(self.patches_side), indexing="ij")
        tok = (i // self.k) * self.tokens_side + j // self.k
        return tok.flatten(), torch.zeros(self.patches_side ** 2, dtype=torch.long)

    def hf_inputs(self, ids, images):
        pv = torch.cat([im.tensors["pixel_values"] for im in images]).to(self.device, self.model.dtype)
        ids = ids.to(self.device)
        return dict(input_ids=ids, pixel_values=pv, token_type_ids=(ids == self.image_token_id).long(),
                    attention_mask=torch.ones_like(ids))

    def masks(self, ids, attention_mask, cache, q_len):
        """Full-sequence masks for the last q_len query tokens: causal OR same-image-block, with the sliding
        window for local layers, and padding. Built from the whole sequence's image blocks, never a chunk's."""
        b, L = ids.shape
        is_img = ids == self.image_token_id
        start = is_img & ~torch.nn.functional.pad(is_img, (1, 0))[:, :-1]
        block = torch.where(is_img, start.long().cumsum(-1), 0)
        q = torch.arange(L - q_len, L)
        k = torch.arange(L)
        causal = k[None, :] <= q[:, None]
        same = (block[:, L - q_len:, None] == block[:, None, :]) & (block[:, L - q_len:, None] > 0)
        full = causal[None] | same
        if attention_mask is not None:  # padding keys off; a pad query still sees itself (no empty rows)
            full = (full & attention_mask.bool()[:, None, :]) | (k[None, :] == q[:, None])[None]
        window = self.text_config.sliding_window
        sliding = full & (q[:, None] - k[None, :] < window)[None]
        kind = self.lm.config._attn_implementation
        return {"full_attention": _as_mask(full, kind, self.model.dtype),
                "sliding_attention": _as_mask(sliding, kind, self.model.dtype)}


def _as_mask(m: torch.Tensor, attn_impl: str, dtype) -> torch.Tensor:
    m = m[:, None]  # (B, 1, q, k)
    if attn_impl == "sdpa":
        return m
    return torch.zeros(m.shape, dtype=dtype).masked_fill(~m, torch.finfo(dtype).min)


ADAPTERS = {"qwen2_5_vl": QwenBackbone, "gemma3": Gemma3Backbone, "llava_ov_1_5": OneVision15Backbone}


def load_backbone(model: str, dtype: str = "fp32", seed: int = 0, quant: str = "none",
                  device: str = "cpu") -> Backbone:
    """A preset name or a local checkpoint directory."""
    from edgevr import presets

    if model in presets.PRESETS:
        m, tok, ip, kind = presets.load_preset(model, seed=seed, dtype=dtype)
    else:
        m, tok, ip, kind = presets.load_checkpoint(model, dtype=dtype)
    if quant != "none":
        from edgevr.quant import quantize_bnb

        m = quantize_bnb(m, quant)
    for p in m.parameters():
        p.requires_grad_(False)
    if device != "cpu":
        if device == "cuda" and not torch.cuda.is_available():
            raise EdgevrError("--device cuda: no CUDA device is available to torch (is this a CPU build?)")
        m = m.to(device)
    return ADAPTERS[kind](m, tok, ip, name=model)
