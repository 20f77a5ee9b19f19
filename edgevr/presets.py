"""Model presets, as data: tiny/small random models of the real transformers classes, shape-only public shapes,
and the trained models shipped inside the package (SHIPPED: loaded as checkpoints, from edgevr/models/NAME).
Building and loading them is edgevr.backbones.load's job. Nothing here ever downloads."""

from __future__ import annotations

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

def _qwen25(name: str, text: dict, rope: tuple, vision: dict, max_tokens: int, shape_only: bool = False) -> Preset:
    """A Qwen2.5-VL shape: rope = (theta, mrope_section); the vision tower's 14 px patches, 2 frames, 2x2 merge;
    images of up to max_tokens LLM tokens (28 x 28 px each)."""
    theta, section = rope
    text = dict(text, rope_parameters=dict(rope_type="default", rope_theta=theta, mrope_section=section))
    vision = dict(vision, patch_size=14, temporal_patch_size=2, spatial_merge_size=2)
    return Preset(name, "qwen2_5_vl", text, vision, image=dict(min_pixels=56 * 56, max_pixels=28 * 28 * max_tokens),
                  shape_only=shape_only)


PRESETS = {
    "tiny-qwen2.5-vl": Preset("tiny-qwen2.5-vl", "qwen2_5_vl", _QWEN_TINY_TEXT, _QWEN_TINY_VISION,
                              image=dict(min_pixels=56 * 56, max_pixels=28 * 28 * 48)),
    "small-qwen2.5-vl": _qwen25(
        "small-qwen2.5-vl",
        dict(hidden_size=512, num_hidden_layers=12, num_attention_heads=8, num_key_value_heads=4,
             intermediate_size=1408), (1e6, [8, 12, 12]),
        dict(depth=8, hidden_size=384, intermediate_size=1024, num_heads=6, window_size=112, out_hidden_size=512,
             fullatt_block_indexes=[3, 7]), 1280),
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
    "qwen2.5-vl-7b": _qwen25(
        "qwen2.5-vl-7b",
        dict(hidden_size=3584, num_hidden_layers=28, num_attention_heads=28, num_key_value_heads=4,
             intermediate_size=18944, vocab_size=152064), (1e6, [16, 24, 24]),
        dict(depth=32, hidden_size=1280, intermediate_size=3420, num_heads=16, window_size=112, out_hidden_size=3584,
             fullatt_block_indexes=[7, 15, 23, 31]), 1280, shape_only=True),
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


def reduced(p: Preset, text_layers: int, vision_layers: int, full_vision: list[int]) -> Preset:
    """A public shape at full width cut to a few layers: allocatable on a CPU, seeded random weights, the
    tokenizer's vocabulary (speed and quantisation at the real layer shapes, not answers)."""
    text = dict(p.text, num_hidden_layers=text_layers)
    text.pop("vocab_size", None)
    if "layer_types" in text:
        text["layer_types"] = text["layer_types"][:text_layers]
    key = "depth" if "depth" in p.vision else "num_hidden_layers"
    vision = dict(p.vision, **{key: vision_layers})
    if "fullatt_block_indexes" in vision:
        vision["fullatt_block_indexes"] = full_vision
    return Preset(f"{p.name}-L{text_layers}V{vision_layers}", p.kind, text, vision, dict(p.image), dict(p.extra))


PRESETS["qwen2.5-vl-7b-L2V2"] = reduced(PRESETS["qwen2.5-vl-7b"], 2, 2, [1])

MODELS_DIR = Path(__file__).resolve().parent / "models"

# Trained models shipped as package data (edgevr/models/NAME: a checkpoint directory with its trained reasoner in
# reasoner/, and TRAINING.json). The Preset is the architecture the recipe trains (training/mini/); the vocabulary
# comes from the model's own tokenizer.
SHIPPED = {
    "mini-social": _qwen25(
        "mini-social",
        dict(hidden_size=192, num_hidden_layers=4, num_attention_heads=6, num_key_value_heads=2,
             intermediate_size=512, max_position_embeddings=2048), (1e4, [4, 6, 6]),
        dict(depth=3, hidden_size=128, intermediate_size=256, num_heads=4, window_size=112, out_hidden_size=192,
             fullatt_block_indexes=[2]), 48),
}


def shipped_dir(name: str) -> Path:
    """The directory of a shipped model; a one-line error when this install lacks its files."""
    d = MODELS_DIR / name
    if not (d / "config.json").is_file():
        raise EdgevrError(f"model {name!r} is not part of this install ({d} has no config.json); reinstall edgevr, "
                          f"or train it with training/mini/train.py --install")
    return d


def shipped_reasoner(name: str, order: str, no_mlp: bool = False) -> Path | None:
    """The trained reasoner shipped with a model for `order` (reasoner/ is image_first; reasoner-no_mlp/ the
    no-MLP ablation's, image_first), or None."""
    r = shipped_dir(name) / ("reasoner" + ("-no_mlp" if no_mlp else "") + ("" if order == "image_first" else f"-{order}"))
    return r if (r / "reasoner.json").is_file() else None
