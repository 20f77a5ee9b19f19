"""The manifest's native_decode section: the decoder as edgevr.decodepack reads it, each array a view of the
decoder's external data file (decoder.onnx.data) at its offset, or of its transpose there (ONNX MatMul holds the
torch weight as (in, out)); the rope tables per layer type. The deploy runtime (edgevr.deploy.native) then decodes
with the hand-fused kernel, torch-free, instead of ORT. fp32 only: a quantised artifact keeps its step graph."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import torch

from edgevr import index
from edgevr.nativestep import Unsupported, decoder_tensors

STATIC_ROPE = ("default", "linear")  # rope types whose inv_freq never changes with the sequence


def _external(root: Path) -> dict:
    """{(shape, sha256): (file, offset)} of decoder.onnx's fp32 initializers held in external data."""
    import onnx

    out, cache = {}, {}
    for t in onnx.load(str(root / "decoder.onnx"), load_external_data=False).graph.initializer:
        if t.data_type != onnx.TensorProto.FLOAT or t.data_location != onnx.TensorProto.EXTERNAL:
            continue
        loc = {e.key: e.value for e in t.external_data}
        name, offset, length = loc["location"], int(loc.get("offset", 0)), int(loc["length"])
        if name not in cache:
            cache[name] = np.memmap(root / name, dtype=np.uint8, mode="r")
        digest = hashlib.sha256(cache[name][offset:offset + length].tobytes()).hexdigest()
        out.setdefault((tuple(t.dims), digest), (name, offset))
    return out


def _key(a: np.ndarray) -> tuple:
    return tuple(a.shape), hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()


def rope_params(bb) -> dict:
    """layer type -> {inv_freq, scaling, mrope_section} of the LLM's rotary embedding(s); Unsupported for rope
    types that change with the sequence."""
    r, tc = bb.lm.rotary_emb, bb.text_config
    types = sorted(set(getattr(tc, "layer_types", None) or ["full_attention"]))
    out = {}
    for t in types:
        kind = r.rope_type[t] if isinstance(getattr(r, "rope_type", None), dict) else getattr(r, "rope_type", None)
        if kind not in STATIC_ROPE:
            raise Unsupported(f"its rope type {kind!r} changes with the sequence")
        inv = getattr(r, f"{t}_inv_freq", None)
        inv = r.inv_freq if inv is None else inv
        scale = getattr(r, f"{t}_attention_scaling", getattr(r, "attention_scaling", 1.0))
        section = list(map(int, r.mrope_section)) if bb.mrope else None
        out[t] = dict(inv_freq=[float(x) for x in inv.float().tolist()], scaling=float(scale), mrope_section=section)
    return out


def native_section(bb, root: Path, quant: str) -> dict:
    """The section, or {file: null, reason} where the artifact decodes on ORT."""
    if quant != "none":
        return dict(file=None, reason=f"the kernel is fp32: a {quant} artifact decodes on its ORT graphs")
    try:
        spec, tensors = decoder_tensors(bb)
        rope = rope_params(bb)
    except Unsupported as e:
        return dict(file=None, reason=str(e))
    held, arrays, files = _external(root), {}, set()
    for name, t in tensors.items():
        a, applied = t.detach().numpy(), False
        hit, transposed = held.get(_key(a)), False
        if hit is None and a.ndim == 2:
            hit, transposed = held.get(_key(a.T)), True
        if hit is None and a.ndim == 1 and spec.norm_offset:  # the graph folded Gemma's 1 + weight
            hit, applied = held.get(_key((a + np.float32(spec.norm_offset)).astype(np.float32))), True
        if hit is None:
            return dict(file=None, reason=f"{name} is not in the decoder's external data, as it is or transposed")
        files.add(hit[0])
        arrays[name] = dict(offset=hit[1], shape=list(a.T.shape if transposed else a.shape), transposed=transposed,
                            offset_applied=applied)
    if len(files) != 1:
        return dict(file=None, reason=f"the decoder's weights are in {len(files)} files")
    return dict(file=files.pop(), spec=spec.section(), arrays=arrays, rope=rope)


def export_native(bb, root: Path, cfg) -> dict:
    """The section where the kernel reproduces the torch step (checked on a random cache), else its reason."""
    from edgevr.export.step import STEP_TOL

    if not cfg.native_decode:
        return dict(file=None, reason="not asked for (ExportConfig.native_decode=False)")
    sec = native_section(bb, root, cfg.quant)
    if sec["file"]:
        err = native_error(bb, root, sec)
        if not err <= STEP_TOL:
            return dict(file=None, reason=f"the native step differs from the torch step by {err:.2e} (> {STEP_TOL})")
        sec["max_error"] = err
    return sec


def native_error(bb, root: Path, section: dict) -> float:
    """One step on a random cache, the deploy runtime's native step vs the torch eager step: max |d| / max(1, max
    |ref|) over the logits."""
    from edgevr.deploy.native import open_native
    from edgevr.runtime import KVCache

    tc = bb.text_config
    n, nkv, hd = tc.num_hidden_layers, tc.num_key_value_heads, section["spec"]["D"]
    past = (getattr(bb, "window", None) or 4) + 5
    g = torch.Generator().manual_seed(0)
    kv = [(torch.randn(1, nkv, past, hd, generator=g), torch.randn(1, nkv, past, hd, generator=g)) for _ in range(n)]
    cache = KVCache()
    for i, (k, v) in enumerate(kv):
        cache.update(k, v, i)
    ids, mask = torch.tensor([[7]]), np.ones((1, past + 1), dtype=np.int64)
    pos = np.full((3, 1, 1) if bb.mrope else (1, 1), past, dtype=np.int64)
    with torch.no_grad():
        ref, _ = bb.llm(bb.embed(ids, None), pos, bb.decode_attention(mask), cache=cache, use_cache=True)
        ref = bb.logits(ref[:, -1]).float().numpy()
    native = open_native(root, dict(native_decode=section), ["CPUExecutionProvider"], threads=1)
    bufs = [np.concatenate([t.numpy(), np.zeros((1, nkv, 1, hd), np.float32)], 2) for pair in kv for t in pair]
    window = getattr(bb, "window", None)
    masks = index.decode_masks(mask, window) if window else None
    got = native.step(bb.embed(ids, None).numpy()[0], pos, bufs[0::2], bufs[1::2], past, masks)
    return float(np.abs(got - ref).max() / max(1.0, np.abs(ref).max()))
