"""Model presets: tiny/small random models of the real transformers classes, shape-only public shapes,
the trained models shipped inside the package (SHIPPED: loaded as checkpoints, from edgevr/models/NAME), and
local checkpoint directories. Nothing here ever downloads."""

from __future__ import annotations

import contextlib
import json
import math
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


MODELS_DIR = Path(__file__).resolve().parent / "models"

# Trained models shipped as package data (edgevr/models/NAME: a checkpoint directory with its trained reasoner in
# reasoner/, and TRAINING.json). The Preset is the architecture the recipe trains (training/mini/); the vocabulary
# comes from the model's own tokenizer.
SHIPPED = {
    "mini-social": Preset(
        "mini-social", "qwen2_5_vl",
        dict(hidden_size=192, num_hidden_layers=4, num_attention_heads=6, num_key_value_heads=2,
             intermediate_size=512, max_position_embeddings=2048,
             rope_parameters=dict(rope_type="default", rope_theta=1e4, mrope_section=[4, 6, 6])),
        dict(depth=3, hidden_size=128, intermediate_size=256, num_heads=4, patch_size=14, temporal_patch_size=2,
             spatial_merge_size=2, window_size=112, out_hidden_size=192, fullatt_block_indexes=[2]),
        image=dict(min_pixels=56 * 56, max_pixels=28 * 28 * 48)),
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
                p.copy_((torch.randn(p.shape, generator=g) * p.shape[0] ** -0.5).to(p.device, p.dtype))


def load_preset(name: str, seed: int = 0, dtype: str = "fp32", device: str = "cpu"):
    """(model, tokenizer, image_processor, kind) for a tiny/small preset, with seeded random weights. A shape-only
    preset (the public shapes) is materialised only on an accelerator (device != "cpu"): its seeded random weights
    are initialised directly there, in `dtype`, never allocated on the host (speed checks without a download)."""
    import torch

    p = PRESETS[name]
    if p.shape_only and str(device).split(":")[0] == "cpu":
        raise EdgevrError(f"preset {name!r} is shape-only (FLOP/memory accounting); run it with --flops-only, "
                          f"with --device cuda (seeded random weights made on the GPU), or pass --model "
                          f"/path/to/checkpoint for real weights")
    tok = build_tokenizer(p.kind)
    cfg = build_config(p, tok)
    cfg._attn_implementation = "sdpa"
    torch.manual_seed(seed)
    if str(device).split(":")[0] != "cpu":
        if str(device).startswith("cuda"):
            torch.cuda.manual_seed_all(seed)
        model = materialize(cfg, p.kind, device, dtype)
    else:
        model = _model_class(p.kind)(cfg)
    _reinit_random(model, seed)
    model.generation_config.eos_token_id = cfg.get_text_config().eos_token_id
    model.generation_config.pad_token_id = cfg.get_text_config().pad_token_id
    model = model.to(torch_dtype(dtype)).eval()
    return model, tok, build_image_processor(p.kind, p.image), p.kind


def materialize(cfg, kind: str, device: str, dtype: str):
    """The model built directly on `device` in `dtype` (transformers' own random init runs there)."""
    import torch

    prev = torch.get_default_dtype()
    torch.set_default_dtype(torch_dtype(dtype))
    try:
        with torch.device(device):
            return _model_class(kind)(cfg)
    finally:
        torch.set_default_dtype(prev)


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


PICKLE_SUFFIXES = (".bin", ".pt", ".pth", ".ckpt", ".pkl", ".pickle")


def _read_json_object(f: Path, what: str) -> dict:
    try:
        value = json.loads(f.read_text(encoding="utf-8"), parse_constant=lambda c: _bad_constant(c))
    except (json.JSONDecodeError, ValueError) as e:  # UnicodeDecodeError is a ValueError
        raise EdgevrError(f"{what} is not valid JSON ({' '.join(str(e).split())})") from None
    except OSError as e:
        raise EdgevrError(f"{what} cannot be read ({e.strerror or e})") from None
    if not isinstance(value, dict):
        raise EdgevrError(f"{what} must be a JSON object, got {type(value).__name__}")
    return value


def _bad_constant(c):
    raise ValueError(f"{c} is not allowed")


def _first_line(e: BaseException) -> str:
    if isinstance(e, KeyError):
        return f"missing key {e}"
    lines = [line.strip() for line in str(e).splitlines() if line.strip()]
    if not lines:
        return type(e).__name__
    out = lines[0] + (" " + lines[1] if lines[0].endswith(":") and len(lines) > 1 else "")
    return out[:300]


def check_safetensors(f: Path, what: str) -> list[str]:
    """The tensor names of a safetensors file, after checking its header covers the file (a truncated file, a
    pickle renamed to .safetensors or random bytes are refused here; nothing is unpickled)."""
    from safetensors import safe_open

    if f.stat().st_size < 8:
        raise EdgevrError(f"{what} is not a safetensors file ({f.stat().st_size} bytes)")
    try:
        with safe_open(str(f), framework="numpy") as st:
            return list(st.keys())
    except Exception as e:  # SafetensorError for bad headers, truncation
        raise EdgevrError(f"{what} is not a valid safetensors file (truncated, or not safetensors: "
                          f"{_first_line(e)})") from None


def _pickles(d: Path) -> list[str]:
    return sorted(p.name for p in d.iterdir() if p.is_file() and p.suffix.lower() in PICKLE_SUFFIXES)


def nonfinite_tensor(named_tensors) -> str | None:
    """The name of the first floating-point tensor with a NaN or an infinity (checked in chunks: no copy of a
    large tensor is made), or None."""
    import torch

    for name, t in named_tensors:
        if not t.is_floating_point() or t.device.type == "meta":
            continue
        flat = t.detach().reshape(-1)
        for chunk in flat.split(1 << 24):
            if not bool(torch.isfinite(chunk).all()):
                return name
    return None


def check_adapter_dir(path: str | Path) -> Path:
    """A LoRA adapter directory that is safe to hand to peft: adapter_config.json a valid LORA config and
    adapter_model.safetensors present, valid and finite. Refuses pickled adapters (adapter_model.bin) and
    configs without weights (peft would try the hub). Returns the directory; raises a one-line EdgevrError."""
    d = Path(path)
    if not d.is_dir():
        raise EdgevrError(f"LoRA adapter {path}: not a directory")
    cfg_file, weights = d / "adapter_config.json", d / "adapter_model.safetensors"
    if not cfg_file.is_file():
        raise EdgevrError(f"LoRA adapter {path}: no adapter_config.json")
    if not weights.is_file():
        pick = _pickles(d)
        if pick:
            raise EdgevrError(f"LoRA adapter {path}: only pickled weights ({', '.join(pick)}); edgevr never "
                              f"unpickles: save the adapter with safe_serialization (adapter_model.safetensors)")
        raise EdgevrError(f"LoRA adapter {path}: no adapter_model.safetensors")
    c = _read_json_object(cfg_file, f"LoRA adapter {path}: adapter_config.json")
    if c.get("peft_type") != "LORA":
        raise EdgevrError(f"LoRA adapter {path}: adapter_config.json peft_type must be 'LORA', "
                          f"got {c.get('peft_type')!r}")
    r, alpha, drop = c.get("r"), c.get("lora_alpha"), c.get("lora_dropout", 0.0)
    if isinstance(r, bool) or not isinstance(r, int) or not 1 <= r <= 1 << 16:
        raise EdgevrError(f"LoRA adapter {path}: adapter_config.json r must be a positive integer, got {r!r}")
    if isinstance(alpha, bool) or not isinstance(alpha, (int, float)) or not 0 < alpha < 1e6:
        raise EdgevrError(f"LoRA adapter {path}: adapter_config.json lora_alpha must be a positive number, "
                          f"got {alpha!r}")
    if isinstance(drop, bool) or not isinstance(drop, (int, float)) or not 0 <= drop < 1:
        raise EdgevrError(f"LoRA adapter {path}: adapter_config.json lora_dropout must be in [0, 1), got {drop!r}")
    tm = c.get("target_modules")
    if not (isinstance(tm, str) or (isinstance(tm, list) and tm and all(isinstance(x, str) for x in tm))):
        raise EdgevrError(f"LoRA adapter {path}: adapter_config.json target_modules must be a string or a list "
                          f"of module names, got {tm!r}")
    names = check_safetensors(weights, f"LoRA adapter {path}: adapter_model.safetensors")
    if not names:
        raise EdgevrError(f"LoRA adapter {path}: adapter_model.safetensors holds no tensors")
    from safetensors.torch import load_file

    bad = nonfinite_tensor(load_file(str(weights)).items())
    if bad:
        raise EdgevrError(f"LoRA adapter {path}: tensor {bad} has NaN or infinite values")
    return d


@contextlib.contextmanager
def _quiet_transformers():
    """No load reports or progress bars from transformers: a refused checkpoint is one line on stderr."""
    from transformers.utils import logging as hf_logging

    verbosity, bars = hf_logging.get_verbosity(), hf_logging.is_progress_bar_enabled()
    hf_logging.set_verbosity_error()
    hf_logging.disable_progress_bar()
    try:
        yield
    finally:
        hf_logging.set_verbosity(verbosity)
        if bars:
            hf_logging.enable_progress_bar()


def _shape(s) -> str:
    return "x".join(str(int(x)) for x in s)


def load_checkpoint(path: str, dtype: str = "fp32"):
    """A local checkpoint directory (config.json, safetensors weights, tokenizer, preprocessor config).
    Every problem is a one-line EdgevrError: missing or unexpected tensors, shapes that do not match the config,
    NaN/inf weights, truncated or pickled weight files (never unpickled), a wrong model_type, a broken tokenizer,
    chat template or preprocessor config."""
    from transformers import AutoTokenizer

    d = shipped_dir(path) if path in SHIPPED else Path(path)
    if not d.is_dir():
        raise EdgevrError(f"model {path!r} is neither a preset ({', '.join([*SHIPPED, *PRESETS])}) nor a local "
                          f"directory")
    cfg_file = d / "config.json"
    if not cfg_file.is_file():
        raise EdgevrError(f"checkpoint {path} is incomplete: no config.json")
    config = _read_json_object(cfg_file, f"checkpoint {path}: config.json")
    model_type = config.get("model_type")
    kind = kind_of_model_type(model_type) if isinstance(model_type, str) else None
    from edgevr.backbones import ADAPTERS

    if kind is None:
        raise EdgevrError(f"checkpoint {path}: model_type {model_type!r} is not supported "
                          f"(supported: {', '.join(a.model_type for a in ADAPTERS.values())})")
    arch = config.get("architectures")
    mine, others = ADAPTERS[kind].model_class, {a.model_class for k, a in ADAPTERS.items() if k != kind}
    if isinstance(arch, list) and mine not in arch and others & set(map(str, arch)):
        raise EdgevrError(f"checkpoint {path}: config.json says model_type {model_type!r} but architectures "
                          f"{arch!r} (expected {mine})")
    shards = sorted(d.glob("*.safetensors"))
    if not shards:
        pick = _pickles(d)
        if pick:
            raise EdgevrError(f"checkpoint {path}: only pickled weights ({', '.join(pick)}); edgevr never unpickles: "
                              f"convert them to *.safetensors")
        raise EdgevrError(f"checkpoint {path} is incomplete: no *.safetensors weights")
    index = d / "model.safetensors.index.json"
    if index.is_file():
        wm = _read_json_object(index, f"checkpoint {path}: model.safetensors.index.json").get("weight_map")
        if not isinstance(wm, dict) or not all(isinstance(v, str) for v in wm.values()):
            raise EdgevrError(f"checkpoint {path}: model.safetensors.index.json has no weight_map of file names")
        absent = sorted({v for v in wm.values() if "/" in v or not (d / v).is_file()})
        if absent:
            raise EdgevrError(f"checkpoint {path} is incomplete: shard {absent[0]} listed in "
                              f"model.safetensors.index.json is missing ({len(absent)} missing)")
    for f in shards:
        check_safetensors(f, f"checkpoint {path}: {f.name}")
    if not ((d / "tokenizer.json").is_file() or (d / "tokenizer_config.json").is_file()):
        raise EdgevrError(f"checkpoint {path} is incomplete: no tokenizer files")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    try:
        with _quiet_transformers():
            model, info = _model_class(kind).from_pretrained(
                str(d), dtype=torch_dtype(dtype), local_files_only=True, use_safetensors=True,
                attn_implementation="sdpa", output_loading_info=True, ignore_mismatched_sizes=True)
    except EdgevrError:
        raise
    except Exception as e:  # config values of the wrong type, unreadable shards, ...: all the user's to fix
        raise EdgevrError(f"checkpoint {path} could not be loaded: {_first_line(e)}") from None
    mismatched = list(info.get("mismatched_keys") or [])
    if mismatched:
        key, ck, want = (list(mismatched[0]) + [None, None])[:3]
        shapes = f" (checkpoint {_shape(ck)}, config {_shape(want)})" if ck is not None and want is not None else ""
        raise EdgevrError(f"checkpoint {path}: weights do not match config.json: {key}{shapes}"
                          f"{f' and {len(mismatched) - 1} more' if len(mismatched) > 1 else ''}")
    missing, unexpected = sorted(info.get("missing_keys") or []), sorted(info.get("unexpected_keys") or [])
    if missing or unexpected:
        parts = ([f"{len(missing)} tensors missing (e.g. {missing[0]})"] if missing else []) + \
            ([f"{len(unexpected)} unexpected (e.g. {unexpected[0]})"] if unexpected else [])
        raise EdgevrError(f"checkpoint {path} does not match its {model_type} config: {', '.join(parts)}; "
                          f"refusing to run with newly initialised weights")
    bad = nonfinite_tensor(model.named_parameters())
    if bad:
        raise EdgevrError(f"checkpoint {path}: weight {bad} has NaN or infinite values")
    try:
        with _quiet_transformers():
            tok = AutoTokenizer.from_pretrained(str(d), local_files_only=True)
    except Exception as e:
        raise EdgevrError(f"checkpoint {path}: the tokenizer could not be loaded: {_first_line(e)}") from None
    if not getattr(tok, "is_fast", False):
        raise EdgevrError(f"checkpoint {path}: the tokenizer is not a fast (tokenizer.json) tokenizer")
    n_embed = model.get_input_embeddings().num_embeddings
    image_token = getattr(model.config, "image_token_id", None)
    if image_token is None:
        image_token = getattr(model.config, "image_token_index", None)
    if len(tok) > n_embed:
        raise EdgevrError(f"checkpoint {path}: the tokenizer has {len(tok)} tokens but the model embeds only "
                          f"{n_embed}")
    if not isinstance(image_token, int) or not 0 <= image_token < len(tok) \
            or tok.convert_ids_to_tokens(image_token) is None:
        raise EdgevrError(f"checkpoint {path}: the tokenizer has no token for the config's image_token_id "
                          f"{image_token!r}")
    if tok.chat_template is None:
        tmpl = d / "chat_template.jinja"
        tmpl_json = d / "chat_template.json"
        if tmpl.is_file():
            tok.chat_template = tmpl.read_text()
        elif tmpl_json.is_file():
            ct = _read_json_object(tmpl_json, f"checkpoint {path}: chat_template.json").get("chat_template")
            if not isinstance(ct, str) or not ct:
                raise EdgevrError(f"checkpoint {path}: chat_template.json has no chat_template string")
            tok.chat_template = ct
        else:
            tok.chat_template = _adapter(kind).chat_template
    return model.eval(), tok, _checkpoint_image_processor(d, path, kind), kind


def _checkpoint_image_processor(d: Path, path: str, kind: str):
    settings = {}
    pp = d / "preprocessor_config.json"
    if pp.is_file():
        what = f"checkpoint {path}: preprocessor_config.json"
        pc = _read_json_object(pp, what)
        size = pc.get("size", {})
        if size is None:
            size = {}
        if not isinstance(size, dict):
            raise EdgevrError(f"{what}: size must be an object, got {size!r}")

        def pos_int(key, value, hi=1 << 31):
            if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= hi:
                raise EdgevrError(f"{what}: {key} must be a positive integer, got {value!r}")
            return value

        settings = _adapter(kind).image_settings({**pc, "size": size})
        limits = dict(size=1 << 15, temporal_patch_size=64)
        settings = {k: pos_int(k, v, hi=limits.get(k, 1 << 31)) for k, v in settings.items()}
        if settings.get("min_pixels", 0) > settings.get("max_pixels", 1 << 31):
            raise EdgevrError(f"{what}: min_pixels {settings['min_pixels']} > max_pixels {settings['max_pixels']}")
        for key in ("image_mean", "image_std"):
            v = pc.get(key)
            if v is not None and (not isinstance(v, list) or len(v) != 3 or not all(
                    isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)
                    or (key == "image_std" and not all(x > 0 for x in v))):
                positive = " > 0" if key == "image_std" else ""
                raise EdgevrError(f"{what}: {key} must be a list of 3 finite numbers{positive}, got {v!r}")
    try:
        return build_image_processor(kind, settings)
    except Exception as e:
        raise EdgevrError(f"checkpoint {path}: bad preprocessor settings: {_first_line(e)}") from None
