"""Checks on files a user hands us (checkpoints, adapters): JSON objects without NaN constants, safetensors whose
header covers the file, no pickles, finite tensors. A leaf: it imports only edgevr.errors (torch and
safetensors lazily), so loaders on either side of the package can use it."""

from __future__ import annotations

import json
from pathlib import Path

from edgevr.errors import EdgevrError

PICKLE_SUFFIXES = (".bin", ".pt", ".pth", ".ckpt", ".pkl", ".pickle")


def read_json_object(f: Path, what: str) -> dict:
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


def first_line(e: BaseException) -> str:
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
                          f"{first_line(e)})") from None


def pickles(d: Path) -> list[str]:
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
        pick = pickles(d)
        if pick:
            raise EdgevrError(f"LoRA adapter {path}: only pickled weights ({', '.join(pick)}); edgevr never "
                              f"unpickles: save the adapter with safe_serialization (adapter_model.safetensors)")
        raise EdgevrError(f"LoRA adapter {path}: no adapter_model.safetensors")
    c = read_json_object(cfg_file, f"LoRA adapter {path}: adapter_config.json")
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
