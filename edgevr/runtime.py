"""The torch runtime: the driver's backend protocol on a transformers backbone (edgevr.driver runs the loop),
and Engine, which answers with it. mode naive runs the reference loop (edgevr.loop.run_naive) instead."""

from __future__ import annotations

import copy

import numpy as np
import torch
from transformers import DynamicCache
from transformers.cache_utils import Cache, DynamicLayer

from edgevr.backbones.base import ImageInput
from edgevr.driver import Call, Driver, check_pass1_prompts
from edgevr.errors import EdgevrError
from edgevr.framecache import FrameCache, Scope, bytes_digest, instance_token, total_bytes
from edgevr.loop import prepare, reencode, run_naive
from edgevr.loopengine import LoopEngine
from edgevr.result import Result
from edgevr.sequence import MODES, check_context

__all__ = ["Engine", "KVCache", "TorchBackend", "MODES"]

KV_HEADROOM = 64  # spare columns a cache is allocated with: a decode of up to this many tokens never reallocates


class _GrowingLayer(DynamicLayer):
    """A DynamicLayer whose K/V live in buffers with spare columns: update writes the new columns in place and
    returns views, instead of concatenating a fresh copy of the whole cache for every token (at a 728-token
    cache that copy, and the pages it faults in, was ~40 % of a decode step). Full: the buffer doubles."""

    def __init__(self, **kw):
        self._k = self._v = None
        self._n = 0
        super().__init__(**kw)

    def _set(self, name, t):  # what DynamicLayer's own code assigns (lazy init, crop, reorder): the whole cache
        t = None if t is None or t.numel() == 0 else t
        setattr(self, name, t)
        self._n = 0 if t is None else t.shape[-2]

    keys = property(lambda s: None if s._k is None else s._k[..., :s._n, :], lambda s, t: s._set("_k", t))
    values = property(lambda s: None if s._v is None else s._v[..., :s._n, :], lambda s, t: s._set("_v", t))

    def update(self, key_states, value_states, *args, **kwargs):
        if not self.is_initialized:
            self.lazy_initialization(key_states, value_states)
        n, t = self._n, key_states.shape[-2]
        if self._k is None or n + t > self._k.shape[-2]:
            cap = max(n + t + KV_HEADROOM, 2 * (0 if self._k is None else self._k.shape[-2]))
            self._k, self._v = (self._grown(old, new, cap) for old, new in ((self._k, key_states),
                                                                           (self._v, value_states)))
        self._k[..., n:n + t, :].copy_(key_states)
        self._v[..., n:n + t, :].copy_(value_states)
        self._n = n + t
        return self.keys, self.values

    def _grown(self, old, new, cap):
        buf = new.new_empty(*new.shape[:2], cap, new.shape[-1])
        if old is not None and self._n:
            buf[..., :self._n, :].copy_(old[..., :self._n, :])
        return buf

    def reserve(self, need: int, zero_tail: bool = False) -> None:
        """Room for `need` columns (the doubling rule, KV_HEADROOM spare); zero_tail: zero the never-written
        columns once per buffer (empty memory may hold NaN, which a mask does not hide from a matmul)."""
        if self._k.shape[-2] < need:
            cap = max(need + KV_HEADROOM, 2 * self._k.shape[-2])
            self._k, self._v = self._grown(self._k, self._k, cap), self._grown(self._v, self._v, cap)
        if zero_tail and getattr(self, "_zeroed", None) is not self._k:  # a new buffer (deepcopy maps identity)
            self._k[..., self._n:, :].zero_()
            self._v[..., self._n:, :].zero_()
            self._zeroed = self._k

    def get_seq_length(self) -> int:
        return self._n

    def crop(self, tokens_to_remove: int) -> None:
        if tokens_to_remove < 0:  # the columns stay allocated for the next update
            self._n = max(self._n + tokens_to_remove, 0)
        else:
            super().crop(tokens_to_remove)


class KVCache(DynamicCache):
    """transformers' DynamicCache (same interface, same values) over preallocated, amortised-doubling buffers."""

    def __init__(self):
        Cache.__init__(self, layer_class_to_replicate=_GrowingLayer)


class _Text:
    """The backbone's text side, as edgevr.sequence.build_plan and the driver read it."""

    def __init__(self, bb):
        self.bb = bb
        self.placeholder, self.image_span = bb.placeholder, bb.image_span
        self.chat_prompt, self.encode_text, self.decode = bb.chat_prompt, bb.encode_text, bb.decode
        self.decode_stream = bb.decode_stream
        self.encode_user_text = bb.encode_user_text

    @property
    def max_positions(self):
        return self.bb.max_positions

    @property
    def tokenizer_json(self) -> str:
        return self.bb.tokenizer_json()


class TorchBackend:
    def __init__(self, bb, reasoner=None, decode: str = "eager"):
        self.bb, self.reasoner = bb, reasoner
        self.text = _Text(bb)
        self.eos_ids, self.pad_id, self.image_token_id = bb.eos_ids, bb.pad_id, bb.image_token_id
        self.lora = bb.lora
        self.cuda = bb.device.type == "cuda"
        self.fast = None  # the step's fast path: edgevr.compiled.CompiledStep or edgevr.nativestep.NativeStep
        if decode == "compiled":
            from edgevr.compiled import CompiledStep

            self.fast = CompiledStep(bb, self.eager_step)
        elif decode == "native":
            from edgevr.nativestep import NativeStep

            self.fast = NativeStep(bb, self.eager_step)

    @property
    def has_lora(self) -> bool:
        return self.bb.peft_model is not None

    def sync(self) -> None:
        if self.cuda:
            torch.cuda.synchronize()

    def has_reasoner(self) -> bool:
        return self.reasoner is not None

    def preprocess(self, image):
        return self.bb.preprocess(image)

    def positions(self, ids, mask, images):
        return self.bb.positions(ids, mask, images)

    def encode(self, images):
        return list(torch.split(self.bb.encode(images), [im.n_tokens for im in images]))

    def reencode(self, image, z):
        return reencode(self.bb, self.reasoner, image, z)

    def cat(self, embeds):
        return torch.cat(embeds)

    def new_cache(self):
        return KVCache()

    def fork(self, cache):
        return copy.deepcopy(cache)

    def crop(self, cache, n):
        cache.crop(n - cache.get_seq_length())  # a negative count: the columns stay allocated
        return cache

    def prefill(self, seq, start, stop, image_embeds, cache):
        bb = self.bb
        ids = seq.ids[:, :stop]
        x = bb.embed(torch.from_numpy(ids[:, start:]), image_embeds)
        pos = torch.from_numpy(np.ascontiguousarray(seq.positions[..., start:stop]))
        hidden, cache = bb.llm(x, pos, bb.attention(ids, seq.mask[:, :stop], stop - start), cache=cache,
                               use_cache=cache is not None)
        return hidden, bb.logits(hidden[:, -1]).float(), cache

    def rows(self, hidden, b, rows):
        return hidden[b, torch.from_numpy(rows).to(hidden.device)]

    def host(self, logits):
        p, top = logits.softmax(-1).max(-1)
        return top.tolist(), p.tolist()

    def mask(self, logits, allowed):
        return logits.masked_fill(~torch.from_numpy(allowed).to(logits.device), float("-inf"))

    def step(self, seq, tokens, cache):
        if self.fast is not None:
            return self.fast(seq, tokens, cache)
        return self.eager_step(seq, tokens, cache)

    def eager_step(self, seq, tokens, cache):
        bb = self.bb
        x = bb.embed(torch.tensor(tokens)[:, None], None)
        pos = torch.from_numpy(np.ascontiguousarray(seq.positions[..., -1:]))
        hidden, cache = bb.llm(x, pos, bb.decode_attention(seq.mask), cache=cache, use_cache=True)
        return bb.logits(hidden[:, -1]).float(), cache

    def nbytes(self, x) -> int:
        """Bytes held by a tensor, a preprocessed image or a KV cache (its allocated buffers)."""
        if isinstance(x, torch.Tensor):
            return x.nbytes
        if isinstance(x, ImageInput):
            return sum(t.nbytes for t in x.tensors.values() if isinstance(t, torch.Tensor))
        if isinstance(x, KVCache):
            return total_bytes([[layer._k, layer._v] for layer in x.layers], self.nbytes)
        raise TypeError(f"TorchBackend.nbytes: not one of this backend's values: {type(x).__name__}")


def weights_digest(module) -> str:
    """Content hash of a module's parameters and buffers (the reasoner's identity in frame-cache keys)."""
    return bytes_digest((name, t.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
                        for name, t in module.state_dict().items())


class Engine(LoopEngine):
    """The loop on a torch backbone; mode "naive" runs the independent oracle (edgevr.loop) instead."""

    modes = MODES

    def __init__(self, bb, reasoner=None, order: str = "image_first", ablation: str | None = None,
                 keep_logits: bool = False, frame_cache: FrameCache | None = None, pass2_layout: str = "user_turn",
                 decode: str = "eager"):
        self.bb, self.reasoner, self.order, self.ablation = bb, reasoner, order, ablation
        self.keep_logits, self.pass2_layout, self.decode = keep_logits, pass2_layout, decode
        self.backend = TorchBackend(bb, reasoner, decode)
        scope = Scope(instance_token(bb), None if reasoner is None else weights_digest(reasoner))
        self.driver = Driver(self.backend, order, ablation, frame_cache, pass2_layout, scope)

    def describe(self) -> dict:
        """What this engine resolved to (edgevr.engine's describe contract)."""
        params = dict(backbone=sum(p.numel() for p in self.bb.model.parameters()),
                      reasoner=sum(p.numel() for p in self.reasoner.parameters()) if self.reasoner else 0)
        return dict(backend="torch", model=getattr(self, "model", None) or self.bb.name,
                    reasoner=getattr(self.reasoner, "source", None), order=self.order, ablation=self.ablation,
                    pass2_layout=self.pass2_layout, decode=self.decode, params=params, notes=self._notes())

    def _notes(self) -> list:
        f = self.backend.fast
        return [] if f is None or not f.failed else [f"--decode {self.decode} is off: {f.failed}"]

    @classmethod
    def load(cls, model: str, reasoner: str | None = "auto", dtype: str = "fp32", order="image_first",
             ablation=None, quant: str = "none", seed: int = 0, device: str = "cpu",
             frame_cache: FrameCache | None = None, pass2_layout: str = "user_turn",
             keep_logits: bool = False, decode: str = "eager") -> "Engine":
        from edgevr.backbones import load_backbone
        from edgevr.reasoner import resolve_reasoner

        bb = load_backbone(model, dtype=dtype, seed=seed, quant=quant, device=device)
        spec = None if ablation == "duplicate_image" else reasoner
        r = resolve_reasoner(spec, bb, no_mlp=ablation == "no_mlp", order=order)
        eng = cls(bb, r.to(bb.device) if r is not None else None, order, ablation, keep_logits=keep_logits,
                  frame_cache=frame_cache, pass2_layout=pass2_layout, decode=decode)
        eng.model = model
        return eng

    @torch.no_grad()
    def _run(self, images, prompts, call: Call) -> list[Result]:
        if call.mode != "naive":
            return self.driver.answer_batch(images, prompts, call)
        if call.force_tokens is not None:
            raise EdgevrError("the naive oracle runs transformers' generate: it takes no forced tokens")
        abl = None if self.ablation == "no_mlp" else self.ablation
        check_pass1_prompts(call, len(images))
        firsts = call.pass1_prompts or [None] * len(images)
        prepared = [prepare(self.bb, im, p, self.order, abl, False, self.pass2_layout, q)
                    for im, p, q in zip(images, prompts, firsts)]
        for _, plan in prepared:
            check_context(plan, call.max_new_tokens, self.bb.max_positions, pass2=True)
        rows = call.constraints or [None] * len(prepared)
        out = [run_naive(self.bb, self.reasoner, im, plan, call.max_new_tokens, c and self.driver.guide([c]))
               for (im, plan), c in zip(prepared, rows)]
        if call.on_token is not None:  # generate runs to its end: its tokens are handed on after it, in order
            for b, r in enumerate(out):
                for t in r.tokens:
                    call.on_token(b, t)
        return out
