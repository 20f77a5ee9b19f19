"""The hand-fused decode step's torch-free half (csrc/decode.h): a decoder described as a DecoderSpec and named fp32
arrays becomes an edgevr._C.DecodePack, and Decoder.step runs one token per row over KV buffers of shape
(B, Hkv, capacity, D). The torch runtime (edgevr.nativestep) hands it the LLM's own weights; the deploy runtime
(edgevr.deploy.native) views of decoder.onnx.data, described by the artifact's manifest (`native_decode`).

Array names: "layers.{i}.{slot}" for the DecoderSpec.slots of layer i, "final_norm" and "lm_head". Norm weights
are as the model stores them; the multiplier is norm_offset + weight (Gemma: 1 + weight), made here once."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from edgevr.errors import EdgevrError

try:
    from edgevr import _C
except ImportError:
    _C = None
HAVE_KERNEL = hasattr(_C, "DecodePack")  # edgevr._C is built, with the decode kernel

MATRICES = ("wq", "wk", "wv", "wo", "wg", "wu", "wd")
BIASES = ("bq", "bk", "bv", "bo")
NORMS = ("attn_in", "attn_out", "mlp_in", "mlp_out", "q_norm", "k_norm")
ACTS = ("silu", "gelu_tanh")


@dataclass(frozen=True)
class DecoderSpec:
    d: int
    H: int
    Hkv: int
    D: int
    I: int  # noqa: E741 - the MLP width, as csrc/decode.h names it
    vocab: int
    eps: float
    act: str
    sliding: tuple  # per layer: takes the sliding window's mask and rope
    scaling: tuple  # per layer: the attention's query scale
    slots: tuple  # the slots every layer has (a subset of MATRICES + BIASES + NORMS)
    norm_offset: float = 0.0
    softcap: float | None = None  # the final logits' soft cap (tanh(l / cap) * cap)

    def shape(self, name: str) -> tuple:
        slot = name.rsplit(".", 1)[-1]
        d, q, kv, D, I = self.d, self.H * self.D, self.Hkv * self.D, self.D, self.I
        return dict(final_norm=(d,), lm_head=(self.vocab, d), wq=(q, d), wk=(kv, d), wv=(kv, d), wo=(d, q),
                    wg=(I, d), wu=(I, d), wd=(d, I), bq=(q,), bk=(kv,), bv=(kv,), bo=(d,), q_norm=(D,),
                    k_norm=(D,), attn_in=(d,), attn_out=(d,), mlp_in=(d,), mlp_out=(d,))[slot]

    def names(self) -> list[str]:
        return [f"layers.{i}.{s}" for i in range(len(self.sliding)) for s in self.slots] + ["final_norm", "lm_head"]

    def section(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_section(cls, s: dict, where: str) -> "DecoderSpec":
        """A manifest's spec, checked: one EdgevrError line naming the field."""
        def bad(field, why):
            raise EdgevrError(f"{where}: native_decode.{field} {why}")

        if not isinstance(s, dict):
            bad("spec", "must be an object")
        for k in ("d", "H", "Hkv", "D", "I", "vocab"):
            if isinstance(s.get(k), bool) or not isinstance(s.get(k), int) or not 1 <= s[k] <= 1 << 20:
                bad(k, f"must be an integer in [1, 2^20], got {s.get(k)!r}")
        if s["H"] % s["Hkv"] or s["D"] % 2:
            bad("H", "must be a multiple of Hkv, and D even")
        if not isinstance(s.get("eps"), (int, float)) or not 0 < s["eps"] < 1:
            bad("eps", f"must be in (0, 1), got {s.get('eps')!r}")
        if s.get("act") not in ACTS:
            bad("act", f"must be one of {', '.join(ACTS)}, got {s.get('act')!r}")
        n = s.get("sliding")
        if not isinstance(n, list) or not n or not all(isinstance(x, bool) for x in n):
            bad("sliding", "must be a non-empty list of booleans")
        sc = s.get("scaling")
        if not isinstance(sc, list) or len(sc) != len(n) or not all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and 0 < x < 1e3 for x in sc):
            bad("scaling", "must be one positive number per layer")
        slots = s.get("slots")
        if not isinstance(slots, list) or not set(MATRICES + ("attn_in", "mlp_in")) <= set(slots) or not set(
                slots) <= set(MATRICES + BIASES + NORMS) or ("q_norm" in slots) != ("k_norm" in slots):
            bad("slots", f"must name every matrix and norm the kernel needs, got {slots!r}")
        for k in ("norm_offset", "softcap"):
            v = s.get(k)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not abs(v) < 1e6):
                bad(k, f"must be a number, got {v!r}")
        extra = set(s) - {f for f in cls.__dataclass_fields__}
        if extra:
            bad("spec", f"has unknown keys {', '.join(sorted(extra))}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in s.items()})


class Decoder:
    """A DecoderSpec's arrays (float32, C-contiguous, kept alive here) as one DecodePack; the norms named in
    offset_applied already hold norm_offset + weight (an exporter's constant folding)."""

    def __init__(self, spec: DecoderSpec, arrays: dict, offset_applied: frozenset = frozenset()):
        if not HAVE_KERNEL:
            raise EdgevrError("edgevr._C is not built (pip install .): the native decode step needs it")
        self.spec, self.keep = spec, {}
        for name in spec.names():
            a = arrays.get(name)
            if a is None:
                raise EdgevrError(f"native decode: {name} is missing")
            if a.dtype != np.float32 or tuple(a.shape) != spec.shape(name) or not a.flags.c_contiguous:
                raise EdgevrError(f"native decode: {name} must be C-contiguous float32 of shape {spec.shape(name)}, "
                                  f"got {a.dtype} {tuple(a.shape)}")
            slot = name.rsplit(".", 1)[-1]
            if spec.norm_offset and (slot in NORMS or name == "final_norm") and name not in offset_applied:
                a = (a + np.float32(spec.norm_offset)).astype(np.float32)
            self.keep[name] = a
        n = len(spec.sliding)
        layers = [{s: self.keep[f"layers.{i}.{s}"].ctypes.data for s in spec.slots} for i in range(n)]
        self.pack = _C.DecodePack.from_ptrs(d=spec.d, H=spec.H, Hkv=spec.Hkv, D=spec.D, I=spec.I, vocab=spec.vocab,
                                            eps=spec.eps, act=spec.act, layers=layers, sliding=list(spec.sliding),
                                            scaling=[float(x) for x in spec.scaling],
                                            final_norm=self.keep["final_norm"].ctypes.data,
                                            lm_head=self.keep["lm_head"].ctypes.data)

    def step_ptr(self, x: int, logits: int, B: int, n: int, k: list, v: list, cap: list, rope: dict, masks,
                 threads: int) -> None:
        """Addresses: x (B, d), logits (B, vocab), k/v[l] (B, Hkv, cap[l], D); rope: layer type -> (cos, sin)
        addresses of (B, D) float32; masks: None or (full, sliding) addresses of (B, n + 1) uint8."""
        full = rope["full_attention"]
        sliding = rope.get("sliding_attention", full)
        self.pack.step_ptr(x=x, logits=logits, B=B, n=n, k=k, v=v, cap=cap, cos_full=full[0], sin_full=full[1],
                           cos_sliding=sliding[0], sin_sliding=sliding[1], mask_full=masks[0] if masks else 0,
                           mask_sliding=masks[1] if masks else 0, num_threads=threads)

    def step(self, x: np.ndarray, rope: dict, ks: list, vs: list, n: int, masks=None, threads: int = 0) -> np.ndarray:
        """numpy: x (B, d); rope: type -> (cos, sin) (B, D); ks/vs (B, Hkv, cap, D) float32 buffers, column n
        written; masks: None or (full, sliding) (B, n + 1). Returns the (B, vocab) logits (soft-capped)."""
        sp, B = self.spec, x.shape[0]
        x = np.ascontiguousarray(x, dtype=np.float32).reshape(B, sp.d)
        for buf in list(ks) + list(vs):
            if buf.dtype != np.float32 or not buf.flags.c_contiguous or buf.shape[0] != B or \
                    buf.shape[1] != sp.Hkv or buf.shape[3] != sp.D or buf.shape[2] <= n:
                raise EdgevrError(f"native decode: a K/V buffer of {buf.dtype} {buf.shape} for {B} rows at column {n}")
        rope = {t: tuple(np.ascontiguousarray(c, dtype=np.float32).reshape(B, sp.D) for c in cs)
                for t, cs in rope.items()}
        if masks is not None:
            masks = tuple(np.ascontiguousarray(np.asarray(m).reshape(B, n + 1), dtype=np.uint8) for m in masks)
        logits = np.empty((B, sp.vocab), np.float32)
        self.step_ptr(x.ctypes.data, logits.ctypes.data, B, n, [b.ctypes.data for b in ks],
                      [b.ctypes.data for b in vs], [b.shape[2] for b in ks],
                      {t: (c.ctypes.data, s.ctypes.data) for t, (c, s) in rope.items()},
                      None if masks is None else (masks[0].ctypes.data, masks[1].ctypes.data), threads)
        if sp.softcap:
            logits = (np.tanh(logits / sp.softcap) * sp.softcap).astype(np.float32)
        return logits


def rope_tables(positions: np.ndarray, rope: dict) -> dict:
    """cos/sin (B, D) of one new token per row, per layer type, as transformers' rotary embeddings compute them:
    positions (B, 1), or (3, B, 1) for M-RoPE; rope: type -> {inv_freq, scaling, mrope_section (or None)}."""
    out = {}
    for t, r in rope.items():
        inv = np.asarray(r["inv_freq"], dtype=np.float32)
        pos = np.asarray(positions)[..., -1].astype(np.float32)  # (B,) or (3, B)
        if r.get("mrope_section"):
            pos = np.broadcast_to(pos, (3,) + pos.shape[-1:])
            freqs = pos[..., None] * inv  # (3, B, D/2)
            bounds = np.cumsum([0] + list(r["mrope_section"]))
            freqs = np.concatenate([freqs[i % 3, :, a:b] for i, (a, b) in enumerate(zip(bounds[:-1], bounds[1:]))],
                                   -1)
        else:
            freqs = pos.reshape(-1)[:, None] * inv
        emb = np.concatenate([freqs, freqs], -1)
        s = np.float32(r.get("scaling", 1.0))
        out[t] = ((np.cos(emb) * s).astype(np.float32), (np.sin(emb) * s).astype(np.float32))
    return out
