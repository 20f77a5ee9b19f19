"""The hand-fused decode step (EngineSpec(decode="native"), `--decode native`): TorchBackend.step as one native
call (edgevr._C.DecodePack, csrc/decode.h) over the LLM's own fp32 weights and the KV cache's preallocated
buffers (runtime.KVCache), like gpt-fast's decode but without a compiler: every decoder layer, the final norm and
lm_head run in one OpenMP region, the GEMVs streaming each weight row once; K/V are written in place at column n.
Prefill stays eager (transformers' forward).

What it reads is the adapter's (edgevr.backbones): decode_norms (which RMSNorm sits where: Gemma 3's sandwich
norms), norm_offset (Gemma's 1 + weight) and decode_rope (cos/sin per layer type); the masks are the eager step's
own (index.decode_masks: padding, the sliding window). The pack borrows the weights by address as they are when
the engine is made (Gemma's 1 + weight norms are copies): weights replaced or edited afterwards are not seen.

LoRA layers (peft) are read through their base weights: the driver decodes with the adapters off (they are on in
pass 1 only). Any LLM it cannot run exactly (not fp32 on CPU, quantised modules, biases the kernel has no slot
for, attention soft-capping, another activation) is refused in one line when the engine is made, and the engine
decodes eagerly. The first step is checked against the eager step on the same cache; a mismatch logs one line and
the engine decodes eagerly from then on."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from edgevr import index
from edgevr.decodepack import HAVE_KERNEL, Decoder, DecoderSpec
from edgevr.faststep import FastStep

TOLERANCE = 1e-4  # the first step's largest logit difference from the eager step, relative to max(1, max |logit|)
ACTS = {"silu": "silu", "gelu_pytorch_tanh": "gelu_tanh"}  # config's hidden_act -> the kernel's activation


class Unsupported(Exception):
    """Why an LLM cannot take the native step (one line)."""


def _f32(t: torch.Tensor, name: str, shape: tuple) -> torch.Tensor:
    if tuple(t.shape) != shape:
        raise Unsupported(f"{name} has shape {tuple(t.shape)}, not {shape}")
    if t.dtype != torch.float32 or t.device.type != "cpu":
        raise Unsupported(f"{name} is {t.dtype} on {t.device.type}: the native step is fp32 on CPU")
    return t.detach().contiguous()


def _linear(m, name: str, out: int, inp: int, bias_ok: bool) -> tuple:
    if type(m) is not nn.Linear and type(getattr(m, "base_layer", None)) is nn.Linear and hasattr(m, "lora_A"):
        m = m.base_layer  # a peft LoRA layer: the driver decodes with the adapters off, i.e. on the base weights
    if type(m) is not nn.Linear:
        raise Unsupported(f"{name} is a {type(m).__name__}, not a torch Linear (quantised modules)")
    if m.bias is not None and not bias_ok:
        raise Unsupported(f"{name} has a bias the kernel has no slot for")
    b = None if m.bias is None else _f32(m.bias, f"{name}.bias", (out,))
    return _f32(m.weight, f"{name}.weight", (out, inp)), b


def _eps(m) -> float:
    e = getattr(m, "variance_epsilon", None)
    return float(getattr(m, "eps", None) if e is None else e)


def decoder_tensors(bb) -> tuple[DecoderSpec, dict]:
    """The LLM's decoder as edgevr.decodepack reads it: its spec and its fp32 tensors by name (the tensors the model
    holds, detached, no copy). Unsupported (one line) for what the kernel cannot run exactly."""
    if bb.model.dtype != torch.float32 or bb.device.type != "cpu":
        raise Unsupported(f"the LLM is {bb.model.dtype} on {bb.device.type}: the native step is fp32 on CPU")
    tc, lm = bb.text_config, bb.lm
    act = getattr(tc, "hidden_act", None) or getattr(tc, "hidden_activation", None)
    if act not in ACTS:
        raise Unsupported(f"its activation {act!r} is not one of {', '.join(ACTS)}")
    layer_types = list(getattr(tc, "layer_types", None) or ["full_attention"] * tc.num_hidden_layers)
    if "sliding_attention" in layer_types and getattr(bb, "window", None) is None:
        raise Unsupported("its sliding-window layers have no window mask of the backbone's own")
    d, H, Hkv = int(tc.hidden_size), int(tc.num_attention_heads), int(tc.num_key_value_heads)
    D = int(getattr(tc, "head_dim", None) or d // H)
    I, V = int(tc.intermediate_size), int(bb.model.lm_head.weight.shape[0])
    tensors, scaling, eps, slots = {}, [], set(), None
    for i, ly in enumerate(lm.layers):
        at, mlp, w = ly.self_attn, ly.mlp, {}
        if getattr(at, "attn_logit_softcapping", None):
            raise Unsupported("attention logit soft-capping is not in the kernel")
        for key, mod, out, inp, bias in (("q", at.q_proj, H * D, d, True), ("k", at.k_proj, Hkv * D, d, True),
                                         ("v", at.v_proj, Hkv * D, d, True), ("o", at.o_proj, d, H * D, True),
                                         ("g", mlp.gate_proj, I, d, False), ("u", mlp.up_proj, I, d, False),
                                         ("d", mlp.down_proj, d, I, False)):
            w["w" + key], b = _linear(mod, f"layer {i} {key}_proj", out, inp, bias)
            if b is not None:
                w["b" + key] = b
        norms = dict(bb.decode_norms, **({"q_norm": "self_attn.q_norm", "k_norm": "self_attn.k_norm"}
                                         if hasattr(at, "q_norm") else {}))
        for slot, attr in norms.items():
            m = ly.get_submodule(attr)
            eps.add(_eps(m))
            w[slot] = _f32(m.weight, f"layer {i} {attr}.weight", (D if slot in ("q_norm", "k_norm") else d,))
        if slots is not None and set(w) != set(slots):
            raise Unsupported(f"layer {i} has other weights ({', '.join(sorted(w))}) than layer 0")
        slots = tuple(w)
        tensors.update({f"layers.{i}.{k}": t for k, t in w.items()})
        scaling.append(float(at.scaling))
    eps.add(_eps(lm.norm))
    if len(eps) != 1:
        raise Unsupported(f"its norms have several eps ({sorted(eps)}): the kernel takes one")
    tensors["final_norm"] = _f32(lm.norm.weight, "the final norm.weight", (d,))
    tensors["lm_head"] = _linear(bb.model.lm_head, "lm_head", V, d, False)[0]
    spec = DecoderSpec(d=d, H=H, Hkv=Hkv, D=D, I=I, vocab=V, eps=eps.pop(), act=ACTS[act],
                       sliding=tuple(t == "sliding_attention" for t in layer_types), scaling=tuple(scaling),
                       slots=slots, norm_offset=float(bb.norm_offset),
                       softcap=getattr(tc, "final_logit_softcapping", None) or None)
    return spec, tensors


class NativeModel:
    """One LLM's decoder as a decodepack.Decoder over the model's own tensors (numpy views, no copy)."""

    def __init__(self, bb):
        if not HAVE_KERNEL:
            raise Unsupported("edgevr._C is not built (pip install -e .)")
        self.spec, tensors = decoder_tensors(bb)
        self.decoder = Decoder(self.spec, {k: t.numpy() for k, t in tensors.items()})
        self.tensors = tensors  # the storage the pack reads


def _rows(t: torch.Tensor, B: int, n: int) -> torch.Tensor:
    return t.reshape(B, n).float().contiguous()


class NativeStep(FastStep):
    """TorchBackend.step(seq, tokens, cache) -> (logits, cache) as one native call; `eager` is the backend's own."""

    kind = "native"

    def __init__(self, bb, eager, check: bool = True):
        super().__init__(bb, eager, check)
        try:
            self.model = NativeModel(bb)
        except Unsupported as e:
            self.model = None
            self.give_up(str(e))

    def __call__(self, seq, tokens, cache):
        layers = getattr(cache, "layers", None)
        if self.failed or not layers or any(getattr(la, "_k", None) is None for la in layers):
            return self.eager(seq, tokens, cache)
        bb, nm, n, B = self.bb, self.model, cache.get_seq_length(), len(tokens)
        sp = nm.spec
        if seq.mask.shape != (B, n + 1) or len(layers) != len(sp.sliding):
            self.give_up(f"a step of mask {seq.mask.shape} on a cache of {len(layers)} layers x {n} columns")
            return self.eager(seq, tokens, cache)
        for la in layers:
            la.reserve(n + 1)
            k = la._k
            if (k.shape[0], k.shape[1], k.shape[3]) != (B, sp.Hkv, sp.D) or not (k.is_contiguous() and
                                                                               la._v.is_contiguous()):
                self.give_up(f"a K/V buffer of shape {tuple(k.shape)} for {B} rows")
                return self.eager(seq, tokens, cache)
        x = bb.embed(torch.tensor(tokens)[:, None], None)
        pos = torch.from_numpy(np.ascontiguousarray(seq.positions[..., -1:]))
        rope = {t: tuple(_rows(c, B, sp.D) for c in cs) for t, cs in bb.decode_rope(x, pos).items()}
        masks = [None, None]
        if not seq.mask.all() or any(sp.sliding):
            masks = [np.ascontiguousarray(m.reshape(B, n + 1), dtype=np.uint8)
                     for m in index.decode_masks(seq.mask, getattr(bb, "window", None))]
        x = _rows(x, B, sp.d)
        logits = torch.empty(B, sp.vocab)
        nm.decoder.step_ptr(x.data_ptr(), logits.data_ptr(), B, n, [la._k.data_ptr() for la in layers],
                            [la._v.data_ptr() for la in layers], [la._k.shape[2] for la in layers],
                            {t: (c.data_ptr(), s.data_ptr()) for t, (c, s) in rope.items()},
                            None if masks[0] is None else (masks[0].ctypes.data, masks[1].ctypes.data),
                            torch.get_num_threads())
        if sp.softcap:
            logits = torch.tanh(logits / sp.softcap) * sp.softcap
        return self.finish(seq, tokens, cache, logits, n, TOLERANCE)
