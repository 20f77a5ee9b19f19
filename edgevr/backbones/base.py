"""The adapter interface over the backbones, and what they share: the hint hook at the patch-embedding output,
LoRA on/off, the text side, the token embedding and the bare LLM forward. Per-backbone modules fill in
preprocessing, encoding, the patch unmerge map, positions, masks, the export graph and manifest sections."""

from __future__ import annotations

import contextlib
import contextvars
import threading
from dataclasses import dataclass

import numpy as np
import torch
from PIL import Image

from edgevr import index
from edgevr.errors import EdgevrError

LORA_TARGETS = r".*language_model.*\.(q_proj|k_proj|v_proj|o_proj|gate_proj|up_proj|down_proj)$"

# The hint of the encoder call in progress, per thread/task: several threads can answer on one backbone.
_HINT: contextvars.ContextVar = contextvars.ContextVar("edgevr_hint", default=None)


# transformers' fast tokenizer flips state on its backend per call (split_special_tokens, truncation): one call at a
# time, since a Session tokenizes in its callers' threads while its worker runs the loop (module-level: a backbone
# stays deep-copyable)
_TOKENIZER_LOCK = threading.RLock()


@dataclass
class ImageInput:
    """One preprocessed image: the model's tensors for it and how many LLM tokens it becomes."""

    tensors: dict  # pixel_values (+ image_grid_thw for Qwen / OV-1.5)
    n_tokens: int
    n_patches: int
    grid: tuple = (1, 0, 0)  # (t, h, w) patch grid


class Backbone:
    """Shared behaviour; subclasses fill in what differs per architecture."""

    kind: str
    slots: int  # unmerger outputs per LLM token (patches per token for a reshape, 1 for a replicate)
    mrope: bool = False  # 3-D (t, h, w) positions for the LLM
    bidirectional_images: bool = False  # image tokens attend to their whole image block

    def __init__(self, model, tokenizer, image_processor, name: str = ""):
        self.model, self.tokenizer, self.image_processor, self.name = model, tokenizer, image_processor, name
        self.config = model.config
        self.text_config = model.config.get_text_config()
        self.image_token_id = int(model.config.image_token_id)
        self.llm_width = int(self.text_config.hidden_size)
        self.vocab = int(model.get_input_embeddings().num_embeddings)
        self.peft_model = None  # set by add_lora
        self.patch_embed_module().register_forward_hook(self._patch_embed_hook)
        eos = model.generation_config.eos_token_id
        self.eos_ids = set([eos] if isinstance(eos, int) else (eos or []))
        if tokenizer.eos_token_id is not None:
            self.eos_ids.add(int(tokenizer.eos_token_id))
        self.pad_id = tokenizer.pad_token_id if tokenizer.pad_token_id is not None else 0

    # --- the hint hook -------------------------------------------------------------------------------------
    def _patch_embed_hook(self, module, args, output):
        fn = _HINT.get()
        if fn is None:
            return None
        return self.unflat_patches(fn(self.flat_patches(output)), output)

    @contextlib.contextmanager
    def hinted(self, fn):
        """Within the block, in this thread only, every patch-embedding output `pe` (flat: all patches, vision
        width) becomes fn(pe)."""
        token = _HINT.set(fn)
        try:
            yield
        finally:
            _HINT.reset(token)

    def flat_patches(self, pe: torch.Tensor) -> torch.Tensor:
        return pe

    def unflat_patches(self, flat: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        return flat

    # --- LoRA ----------------------------------------------------------------------------------------------
    def add_lora(self, rank: int = 8, alpha: int = 32, dropout: float = 0.05, path: str | None = None):
        """peft LoRA on every linear layer of the language model (or load a saved adapter from `path`)."""
        from peft import LoraConfig, PeftModel, get_peft_model

        if getattr(self.model, "edgevr_quant", {}).get("method") == "torch-int8":
            raise EdgevrError("LoRA adapters need float linear layers: --quant torch-int8 cannot carry them "
                              "(use --quant none or bnb-*)")
        if path is not None:
            from edgevr.checks import check_adapter_dir

            check_adapter_dir(path)  # safetensors only, a sane adapter_config.json, never the hub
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
        with _TOKENIZER_LOCK:
            return self.tokenizer.apply_chat_template(msgs, add_generation_prompt=True, tokenize=False)

    @property
    def max_positions(self) -> int | None:
        return getattr(self.text_config, "max_position_embeddings", None)

    def encode_text(self, text: str) -> list[int]:
        with _TOKENIZER_LOCK:
            return self.tokenizer(text, add_special_tokens=False)["input_ids"]

    def encode_user_text(self, text: str) -> list[int]:
        """A user's text: special tokens written in it are tokenized as characters."""
        with _TOKENIZER_LOCK:
            return self.tokenizer(text, add_special_tokens=False, split_special_tokens=True)["input_ids"]

    def decode(self, tokens: list[int]) -> str:
        with _TOKENIZER_LOCK:
            return self.tokenizer.decode(tokens, skip_special_tokens=True).strip()

    def tokenizer_json(self) -> str:
        """The fast tokenizer as tokenizer.json text, added tokens included (llguidance's input)."""
        with _TOKENIZER_LOCK:
            return self.tokenizer.backend_tokenizer.to_str()

    def decode_stream(self):
        """An incremental decode (edgevr.textstream.TextStream) whose pieces concatenate to decode(tokens)."""
        from edgevr.textstream import TextStream

        return TextStream(self.tokenizer.backend_tokenizer, _TOKENIZER_LOCK)

    # --- vision ------------------------------------------------------------------------------------------------
    @property
    def vision_width(self) -> int:
        return int(self.config.vision_config.hidden_size)

    def preprocess(self, image: Image.Image) -> ImageInput:
        raise NotImplementedError

    def preprocess_video(self, video) -> ImageInput:
        """An edgevr.sequence.Video as one input (Qwen2.5-VL); the other backbones take none."""
        raise EdgevrError(f"backbone {self.kind} takes no video input (Qwen2.5-VL does)")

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
        ids = torch.as_tensor(ids)
        if ids.numel():  # on the host: no device sync
            index.check_vocab(int(ids.min()), int(ids.max()), self.vocab)
        ids = ids.to(self.device)
        x = self.model.get_input_embeddings()(ids)
        if image_embeds is not None:
            mask = (ids == self.image_token_id).unsqueeze(-1)
            x = x.masked_scatter(mask, image_embeds.to(x.dtype))
        return x

    def positions(self, ids: np.ndarray, mask: np.ndarray, images: list[ImageInput]) -> np.ndarray:
        """Position ids of left-padded rows (B, L): (B, L), or (3, B, L) for M-RoPE."""
        return index.linear_positions(mask)

    def attention(self, ids: np.ndarray, mask: np.ndarray, q_len: int):
        """The LLM's attention_mask argument for the last q_len columns of the rows (None = plain causal)."""
        return None if mask.all() else torch.from_numpy(mask)

    def decode_attention(self, mask: np.ndarray):
        """The attention_mask argument for one new (text) token per row; mask includes it."""
        return None if mask.all() else torch.from_numpy(mask)

    def llm(self, embeds, positions, attention_mask, cache=None, use_cache=False):
        positions = torch.as_tensor(positions).to(self.device)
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

    # --- the hand-fused decode step (edgevr.nativestep): how this LLM's decoder layers read -------------------
    decode_norms = dict(attn_in="input_layernorm", mlp_in="post_attention_layernorm")  # kernel slot -> layer attr
    norm_offset = 0.0  # an RMSNorm multiplies by norm_offset + weight (Gemma: 1 + weight)

    def decode_rope(self, x: torch.Tensor, positions: torch.Tensor) -> dict:
        """(cos, sin), each (B, 1, head_dim), of one new token per row, per layer type."""
        cos_sin = self.lm.rotary_emb(x, positions.to(self.device))
        return {"full_attention": cos_sin, "sliding_attention": cos_sin}

    def hf_inputs(self, ids: torch.Tensor, images: list[ImageInput]) -> dict:
        """Keyword arguments for the transformers model's own forward / generate (the reference path)."""
        raise NotImplementedError

    # --- presets (edgevr.presets): how a tiny/small random model of this family is built ---------------------
    model_class: str  # the transformers class name
    model_type: str  # config.json's model_type
    chat_template: str  # used when a checkpoint ships none
    specials: list[str]

    @classmethod
    def byte_tokenizer(cls):
        """A byte-level BPE tokenizer (256 byte tokens) with the family's special tokens."""
        from tokenizers import Tokenizer, decoders, models, pre_tokenizers

        vocab = {c: i for i, c in enumerate(sorted(pre_tokenizers.ByteLevel.alphabet()))}
        tok = Tokenizer(models.BPE(vocab=vocab, merges=[]))
        tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
        tok.decoder = decoders.ByteLevel()
        tok.add_special_tokens(cls.specials)
        return tok

    @classmethod
    def build_tokenizer(cls):
        raise NotImplementedError

    @classmethod
    def build_image_processor(cls, settings: dict):
        raise NotImplementedError

    @classmethod
    def image_settings(cls, preprocessor_config: dict) -> dict:
        """build_image_processor's settings from a checkpoint's preprocessor_config.json."""
        raise NotImplementedError

    @classmethod
    def build_config(cls, text: dict, vision: dict, extra: dict, ids=None):
        """The transformers config; ids(token) -> id when a tokenizer is known."""
        raise NotImplementedError

    # --- export (edgevr.export) --------------------------------------------------------------------------------
    def vision_graph(self):
        """(module, input names, dynamic axes) of the vision graph: pixels + hint -> image embeddings."""
        raise NotImplementedError

    def preprocess_section(self) -> dict:
        """The manifest's `preprocess` section: what edgevr.deploy.preprocess.build_processor rebuilds."""
        raise NotImplementedError

    def attention_spec(self) -> index.AttentionSpec:
        """How this LLM places and masks its tokens: what the deploy runtime builds positions and masks from."""
        return index.AttentionSpec(mrope=self.mrope, bidirectional_images=self.bidirectional_images,
                                   merge_size=int(getattr(self.config.vision_config, "spatial_merge_size", 1)))

    def attention_section(self) -> dict:
        return self.attention_spec().section()

    def _common_preprocess(self) -> dict:
        ip = self.image_processor
        for flag in ("do_convert_rgb", "do_resize", "do_rescale", "do_normalize"):
            if getattr(ip, flag, True) is False:
                raise EdgevrError(f"the image processor has {flag}=False; the deploy runtime supports the default "
                                  f"pipeline only")
        return dict(resample=int(ip.resample), rescale_factor=float(ip.rescale_factor),
                    image_mean=[float(x) for x in ip.image_mean], image_std=[float(x) for x in ip.image_std])
