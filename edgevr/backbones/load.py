"""Building and loading backbones: seeded random presets (edgevr.presets' data), shape-only models on the meta
device, and local checkpoint directories checked before transformers sees them (edgevr.checks). Nothing here
ever downloads."""

from __future__ import annotations

import contextlib
import math
import os
from pathlib import Path

from edgevr.backbones.base import Backbone
from edgevr.backbones.registry import ADAPTERS
from edgevr.checks import check_safetensors, first_line, nonfinite_tensor, pickles, read_json_object
from edgevr.errors import EdgevrError
from edgevr.presets import PRESETS, SHIPPED, Preset, shipped_dir


def load_backbone(model: str, dtype: str = "fp32", seed: int = 0, quant: str = "none",
                  device: str = "cpu") -> Backbone:
    """A preset name or a local checkpoint directory."""
    import torch

    if model in PRESETS:
        if device == "cuda" and not torch.cuda.is_available():
            raise EdgevrError("--device cuda: no CUDA device is available to torch (is this a CPU build?)")
        m, tok, ip, kind = load_preset(model, seed=seed, dtype=dtype, device=device)
    else:
        m, tok, ip, kind = load_checkpoint(model, dtype=dtype)
    if quant != "none":
        from edgevr.quant import quantize_model

        m = quantize_model(m, quant)
    for p in m.parameters():
        p.requires_grad_(False)
    if device != "cpu":
        if device == "cuda" and not torch.cuda.is_available():
            raise EdgevrError("--device cuda: no CUDA device is available to torch (is this a CPU build?)")
        m = m.to(device)
    return ADAPTERS[kind](m, tok, ip, name=model)


def save_backbone(bb: Backbone, path, dtype: str | None = None, model=None) -> Path:
    """A checkpoint directory load_backbone reads (config, safetensors weights, tokenizer, preprocessor config),
    replaced atomically. model: the weights to save instead of bb.model's (a copy with its LoRA merged); dtype:
    saved as a copy in this dtype (default: as held)."""
    import copy

    from edgevr.files import atomic_dir

    m = bb.model if model is None else model
    if model is None and bb.peft_model is not None:
        raise EdgevrError("save_backbone: the model carries LoRA adapters; pass a merged copy (merge_and_unload)")
    if dtype is not None:
        m = copy.deepcopy(m).to(torch_dtype(dtype))
    with atomic_dir(path) as tmp, quiet_transformers():
        m.save_pretrained(str(tmp))
        bb.tokenizer.save_pretrained(str(tmp))
        bb.image_processor.save_pretrained(str(tmp))
    return Path(path)


def _adapter(kind: str):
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


def model_class(kind: str):
    import transformers

    return getattr(transformers, _adapter(kind).model_class)


def kind_of_model_type(model_type) -> str | None:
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
        model = model_class(p.kind)(cfg)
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
            return model_class(kind)(cfg)
    finally:
        torch.set_default_dtype(prev)


def shape_only_model(name: str):
    """The preset's model on the meta device: real module structure, no memory."""
    import torch

    p = PRESETS[name]
    cfg = build_config(p)
    cfg._attn_implementation = "sdpa"
    with torch.device("meta"):
        model = model_class(p.kind)(cfg)
    return model.eval(), p.kind


def torch_dtype(name: str):
    import torch

    table = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}
    if name not in table:
        raise EdgevrError(f"unknown dtype {name!r}; use one of {', '.join(table)}")
    return table[name]


@contextlib.contextmanager
def quiet_transformers():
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
    config = read_json_object(cfg_file, f"checkpoint {path}: config.json")
    model_type = config.get("model_type")
    kind = kind_of_model_type(model_type) if isinstance(model_type, str) else None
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
        pick = pickles(d)
        if pick:
            raise EdgevrError(f"checkpoint {path}: only pickled weights ({', '.join(pick)}); edgevr never unpickles: "
                              f"convert them to *.safetensors")
        raise EdgevrError(f"checkpoint {path} is incomplete: no *.safetensors weights")
    index = d / "model.safetensors.index.json"
    if index.is_file():
        wm = read_json_object(index, f"checkpoint {path}: model.safetensors.index.json").get("weight_map")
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
        with quiet_transformers():
            model, info = model_class(kind).from_pretrained(
                str(d), dtype=torch_dtype(dtype), local_files_only=True, use_safetensors=True,
                attn_implementation="sdpa", output_loading_info=True, ignore_mismatched_sizes=True)
    except EdgevrError:
        raise
    except Exception as e:  # config values of the wrong type, unreadable shards, ...: all the user's to fix
        raise EdgevrError(f"checkpoint {path} could not be loaded: {first_line(e)}") from None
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
        with quiet_transformers():
            tok = AutoTokenizer.from_pretrained(str(d), local_files_only=True)
    except Exception as e:
        raise EdgevrError(f"checkpoint {path}: the tokenizer could not be loaded: {first_line(e)}") from None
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
            ct = read_json_object(tmpl_json, f"checkpoint {path}: chat_template.json").get("chat_template")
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
        pc = read_json_object(pp, what)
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
        raise EdgevrError(f"checkpoint {path}: bad preprocessor settings: {first_line(e)}") from None
