"""Model presets: tiny/small random models of the real transformers classes, shape-only public shapes,
and local checkpoint directories. Nothing here ever downloads."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

from edgevr.errors import EdgevrError

@dataclass
class Preset:
    name: str
    kind: str  # an adapter in edgevr.backbones.ADAPTERS
    text: dict
    vision: dict
    image: dict = field(default_factory=dict)  # image-processor settings
    extra: dict = field(default_factory=dict)  # top-level config fields
    shape_only: bool = False


_QWEN_TINY_TEXT = dict(hidden_size=64, num_hidden_layers=2, num_attention_heads=4, num_key_value_heads=2,
                       intermediate_size=128, max_position_embeddings=4096,
                       rope_parameters=dict(rope_type="default", rope_theta=1e4, mrope_section=[2, 3, 3]))
_QWEN_TINY_VISION = dict(depth=2, hidden_size=64, intermediate_size=128, num_heads=4, patch_size=14,
                         temporal_patch_size=2, spatial_merge_size=2, window_size=56, out_hidden_size=64,
                         fullatt_block_indexes=[1])

PRESETS = {
    "tiny-qwen2.5-vl": Preset("tiny-qwen2.5-vl", "qwen2_5_vl", _QWEN_TINY_TEXT, _QWEN_TINY_VISION,
                              image=dict(min_pixels=56 * 56, max_pixels=28 * 28 * 48)),
    "small-qwen2.5-vl": Preset(
        "small-qwen2.5-vl", "qwen2_5_vl",
        dict(hidden_size=512, num_hidden_layers=12, num_attention_heads=8, num_key_value_heads=4,
             intermediate_size=1408, rope_parameters=dict(rope_type="default", rope_theta=1e6,
                                                          mrope_section=[8, 12, 12])),
        dict(depth=8, hidden_size=384, intermediate_size=1024, num_heads=6, patch_size=14, temporal_patch_size=2,
             spatial_merge_size=2, window_size=112, out_hidden_size=512, fullatt_block_indexes=[3, 7]),
        image=dict(min_pixels=56 * 56, max_pixels=28 * 28 * 1280)),
    "tiny-gemma3": Preset(
        "tiny-gemma3", "gemma3",
        dict(hidden_size=64, num_hidden_layers=2, num_attention_heads=4, num_key_value_heads=2, head_dim=16,
             intermediate_size=128, layer_types=["sliding_attention", "full_attention"], sliding_window=16,
             query_pre_attn_scalar=16, max_position_embeddings=4096),
        dict(hidden_size=48, intermediate_size=96, num_hidden_layers=2, num_attention_heads=4, image_size=32,
             patch_size=4),
        image=dict(size=32), extra=dict(mm_tokens_per_image=16)),
    "tiny-llava-ov-1.5": Preset(
        "tiny-llava-ov-1.5", "llava_ov_1_5",
        dict(model_type="qwen3", hidden_size=64, num_hidden_layers=2, num_attention_heads=4, num_key_value_heads=2,
             head_dim=16, intermediate_size=128, max_position_embeddings=4096),
        dict(depth=2, hidden_size=64, intermediate_size=128, num_heads=4, patch_size=14, spatial_merge_size=2,
             out_hidden_size=64),
        image=dict(min_pixels=56 * 56, max_pixels=28 * 28 * 48, temporal_patch_size=1)),
    # The public checkpoints' shapes, never allocated: FLOP and memory accounting only.
    "qwen2.5-vl-7b": Preset(
        "qwen2.5-vl-7b", "qwen2_5_vl",
        dict(hidden_size=3584, num_hidden_layers=28, num_attention_heads=28, num_key_value_heads=4,
             intermediate_size=18944, vocab_size=152064,
             rope_parameters=dict(rope_type="default", rope_theta=1e6, mrope_section=[16, 24, 24])),
        dict(depth=32, hidden_size=1280, intermediate_size=3420, num_heads=16, patch_size=14, temporal_patch_size=2,
             spatial_merge_size=2, window_size=112, out_hidden_size=3584, fullatt_block_indexes=[7, 15, 23, 31]),
        image=dict(min_pixels=56 * 56, max_pixels=28 * 28 * 1280), shape_only=True),
    "gemma3-4b": Preset(
        "gemma3-4b", "gemma3",
        dict(hidden_size=2560, num_hidden_layers=34, num_attention_heads=8, num_key_value_heads=4, head_dim=256,
             intermediate_size=10240, vocab_size=262208, sliding_window=1024, query_pre_attn_scalar=256),
        dict(hidden_size=1152, intermediate_size=4304, num_hidden_layers=27, num_attention_heads=16,
             image_size=896, patch_size=14),
        image=dict(size=896), extra=dict(mm_tokens_per_image=256), shape_only=True),
    "llava-ov-1.5-4b": Preset(
        "llava-ov-1.5-4b", "llava_ov_1_5",
        dict(model_type="qwen3", hidden_size=2560, num_hidden_layers=36, num_attention_heads=32,
             num_key_value_heads=8, head_dim=128, intermediate_size=9728, vocab_size=151936),
        dict(depth=24, hidden_size=1024, intermediate_size=4096, num_heads=16, patch_size=14, spatial_merge_size=2,
             out_hidden_size=2560),
        image=dict(min_pixels=56 * 56, max_pixels=28 * 28 * 1280, temporal_patch_size=1), shape_only=True),
}


def _adapter(kind: str):
    from edgevr.backbones import ADAPTERS

    if kind not in ADAPTERS:
        raise EdgevrError(f"unknown backbone kind {kind!r}")
    return ADAPTERS[kind]


def build_tokenizer(kind: str):
    """A byte-level tokenizer (256 byte tokens + the backbone's special tokens), built locally."""
    return _adapter(kind).build_tokenizer()


def build_image_processor(kind: str, settings: dict):
    return _adapter(kind).build_image_processor(settings)


def build_config(p: Preset, tokenizer=None):
    """The transformers config of a preset; token ids come from the tokenizer when one is given."""
    text = dict(p.text)
    if tokenizer is not None:
        text["vocab_size"] = len(tokenizer)
    ids = (lambda t: tokenizer.convert_tokens_to_ids(t)) if tokenizer is not None else None
    return _adapter(p.kind).build_config(text, dict(p.vision), dict(p.extra), ids)


def _model_class(kind: str):
    import transformers

    return getattr(transformers, _adapter(kind).model_class)


def kind_of_model_type(model_type) -> str | None:
    from edgevr.backbones import ADAPTERS

    return next((k for k, a in ADAPTERS.items() if a.model_type == model_type), None)


def _reinit_random(model, seed: int) -> None:
    """Seeded weights everywhere, including the ones transformers zero-initialises (Gemma's projector)."""
    import torch

    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("mm_input_projection_weight"):
                p.copy_(torch.randn(p.shape, generator=g) * p.shape[0] ** -0.5)


def load_preset(name: str, seed: int = 0, dtype: str = "fp32"):
    """(model, tokenizer, image_processor, kind) for a tiny/small preset, with seeded random weights."""
    import torch

    p = PRESETS[name]
    if p.shape_only:
        raise EdgevrError(f"preset {name!r} is shape-only (FLOP/memory accounting); run it with --flops-only, "
                          f"or pass --model /path/to/checkpoint for real weights")
    tok = build_tokenizer(p.kind)
    cfg = build_config(p, tok)
    cfg._attn_implementation = "sdpa"
    torch.manual_seed(seed)
    model = _model_class(p.kind)(cfg)
    _reinit_random(model, seed)
    model.generation_config.eos_token_id = cfg.get_text_config().eos_token_id
    model.generation_config.pad_token_id = cfg.get_text_config().pad_token_id
    model = model.to(torch_dtype(dtype)).eval()
    return model, tok, build_image_processor(p.kind, p.image), p.kind


def shape_only_model(name: str):
    """The preset's model on the meta device: real module structure, no memory."""
    import torch

    p = PRESETS[name]
    cfg = build_config(p)
    cfg._attn_implementation = "sdpa"
    with torch.device("meta"):
        model = _model_class(p.kind)(cfg)
    return model.eval(), p.kind


def torch_dtype(name: str):
    import torch

    table = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}
    if name not in table:
        raise EdgevrError(f"unknown dtype {name!r}; use one of {', '.join(table)}")
    return table[name]


def load_checkpoint(path: str, dtype: str = "fp32"):
    """A local checkpoint directory (config.json, safetensors weights, tokenizer, preprocessor config)."""
    from transformers import AutoTokenizer

    d = Path(path)
    if not d.is_dir():
        raise EdgevrError(f"model {path!r} is neither a preset ({', '.join(PRESETS)}) nor a local directory")
    cfg_file = d / "config.json"
    if not cfg_file.is_file():
        raise EdgevrError(f"checkpoint {path} is incomplete: no config.json")
    try:
        model_type = json.loads(cfg_file.read_text()).get("model_type")
    except json.JSONDecodeError as e:
        raise EdgevrError(f"checkpoint {path}: config.json is not valid JSON ({e})") from None
    kind = kind_of_model_type(model_type)
    if kind is None:
        from edgevr.backbones import ADAPTERS

        raise EdgevrError(f"checkpoint {path}: model_type {model_type!r} is not supported "
                          f"(supported: {', '.join(a.model_type for a in ADAPTERS.values())})")
    if not any(d.glob("*.safetensors")):
        raise EdgevrError(f"checkpoint {path} is incomplete: no *.safetensors weights")
    if not ((d / "tokenizer.json").is_file() or (d / "tokenizer_config.json").is_file()):
        raise EdgevrError(f"checkpoint {path} is incomplete: no tokenizer files")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    try:
        model = _model_class(kind).from_pretrained(str(d), dtype=torch_dtype(dtype), local_files_only=True,
                                                   use_safetensors=True, attn_implementation="sdpa")
        tok = AutoTokenizer.from_pretrained(str(d), local_files_only=True)
    except (OSError, ValueError) as e:
        raise EdgevrError(f"checkpoint {path} could not be loaded: {str(e).splitlines()[0]}") from None
    if tok.chat_template is None:
        tmpl = d / "chat_template.jinja"
        tmpl_json = d / "chat_template.json"
        if tmpl.is_file():
            tok.chat_template = tmpl.read_text()
        elif tmpl_json.is_file():
            tok.chat_template = json.loads(tmpl_json.read_text())["chat_template"]
        else:
            tok.chat_template = _adapter(kind).chat_template
    pp = d / "preprocessor_config.json"
    settings = _adapter(kind).image_settings(json.loads(pp.read_text()) if pp.is_file() else {})
    return model.eval(), tok, build_image_processor(kind, settings), kind
