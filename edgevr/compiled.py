"""The opt-in compiled decode step (EngineSpec(decode="compiled"), `--decode compiled`): TorchBackend.step as one
torch.compile'd graph (inductor) over the KV cache's preallocated buffers (runtime.KVCache). Prefill stays eager.

Shapes: the graph takes each layer's whole buffer (capacity C) and writes the new K/V column at `at` in place
(index_put_). It attends over the n+1 filled columns, a slice whose length comes from the size of `cols` (an empty
(n+1,) tensor), with C and n+1 marked dynamic: one graph serves every length and capacity (one per batch size and
mask kind), and the masks are the eager step's own (none for unpadded Qwen / LLaVA rows: SDPA's GQA path).
shape="capacity" instead attends over all C columns with the mask hiding the unfilled ones (fixed shapes between
reallocations; columns never written are zeroed once per buffer, since empty memory may hold NaN); measured slower
(a mask makes transformers repeat K/V per KV head group every step), kept for benchmarks/bench_torch_step.py.

On CPU the graph is compiled with inductor's freezing: the weights become constants, prepacked for oneDNN (most
of the gain; it holds a second copy of the LLM's weights, and weights changed in place after the compile are not
seen). Dynamo guards on each parameter's identity, so another backbone gets its own graph.

The compile is paid once per machine: inductor's FX-graph and AOT-autograd caches live under cache_dir()
(~/.cache/edgevr/inductor, or $EDGEVR_INDUCTOR_CACHE, or a TORCHINDUCTOR_CACHE_DIR set before edgevr starts), so a
second process compiles warm.

The first compiled step of each CompiledStep is checked against the eager step on the same cache; a mismatch (or
a compile error) logs one line and the engine decodes eagerly from then on.

CUDA: the same code, selected by the device, compiles shape="capacity", static, with mode="reduce-overhead" (CUDA
graphs: one shape per graph, so one graph per capacity). UNTESTED on a GPU: written, never run. Expect to check
there that cudagraphs are not skipped for the mutated K/V inputs (the buffers are inputs here, not module buffers as
in gpt-fast) and that the recompile limit (8 per code object) is not reached by many capacities."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch._inductor.config as inductor_config

from edgevr import index
from edgevr.faststep import FastStep

CACHE_ENV = "EDGEVR_INDUCTOR_CACHE"
_USER_INDUCTOR_DIR = os.environ.get("TORCHINDUCTOR_CACHE_DIR")  # read before inductor writes its /tmp default there


def cache_dir() -> Path:
    """$EDGEVR_INDUCTOR_CACHE, else a TORCHINDUCTOR_CACHE_DIR the user set, else ~/.cache/edgevr/inductor."""
    return Path(os.environ.get(CACHE_ENV) or _USER_INDUCTOR_DIR or Path.home() / ".cache" / "edgevr" / "inductor")


def use_disk_cache() -> Path:
    """Point this process's inductor caches (FX graphs, AOT autograd, compiled C++) at cache_dir() and turn them on.
    Assigned, not defaulted: inductor writes its /tmp default into TORCHINDUCTOR_CACHE_DIR the first time it looks."""
    import torch._functorch.config as aot

    path = cache_dir()
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = str(path)
    inductor_config.fx_graph_cache = True
    aot.enable_autograd_cache = True
    return path


@dataclass(frozen=True)
class CompileConfig:
    mode: str | None = None  # None: inductor's default (CPU); "reduce-overhead" on CUDA (CUDA graphs)
    shape: str = "filled"  # "filled": attend over the n+1 filled columns; "capacity": over the whole buffer
    dynamic: bool = True  # mark the lengths dynamic: one graph for all (False + "capacity": one per capacity)
    check: bool = True  # compare the first compiled step with the eager one
    freezing: bool = True  # CPU: weights as constants, prepacked for oneDNN (a second copy of the weights)

    @classmethod
    def for_device(cls, device: torch.device) -> "CompileConfig":
        if device.type == "cuda":  # a CUDA graph replays one shape: the whole buffer, one graph per capacity
            return cls(mode="reduce-overhead", shape="capacity", dynamic=False, freezing=False)
        return cls()


class StaticView:
    """The cache the attention layers see inside the compiled step: update writes the new column at `at` into each
    layer's buffer in place and returns its first `cols` columns (None: the whole buffer)."""

    def __init__(self, ks, vs, at, cols=None):
        self.ks, self.vs, self.at, self.cols = ks, vs, at, cols

    def update(self, key_states, value_states, layer_idx, *args, **kwargs):
        k, v = self.ks[layer_idx], self.vs[layer_idx]
        k[:, :, self.at] = key_states  # index_put_: inductor writes it in place (index_copy_ copied the buffer)
        v[:, :, self.at] = value_states
        if self.cols is None:
            return k, v
        return k[:, :, :self.cols], v[:, :, :self.cols]


def step_masks(bb, mask: np.ndarray, columns: int) -> dict:
    """The step's mask per layer type over `columns` keys, (B, 1, 1, columns): the eager step's keys
    (index.decode_masks: padding, the sliding window where the backbone has one), False beyond them; None for
    every layer where the eager step passes none."""
    if columns == mask.shape[1] and bb.decode_attention(mask) is None:
        return {"full_attention": None, "sliding_attention": None}
    full, sliding = index.decode_masks(mask, getattr(bb, "window", None))
    pad = ((0, 0), (0, 0), (0, 0), (0, columns - mask.shape[1]))
    impl, dtype = bb.lm.config._attn_implementation, bb.model.dtype

    def as_mask(m):
        m = torch.from_numpy(np.pad(m, pad)).to(bb.device)
        return m if impl == "sdpa" else torch.zeros(m.shape, dtype=dtype, device=m.device).masked_fill(
            ~m, torch.finfo(dtype).min)

    return {"full_attention": as_mask(full), "sliding_attention": as_mask(sliding)}


def tolerance(dtype: torch.dtype) -> float:
    return 1e-4 if dtype == torch.float32 else 2e-2


class CompiledStep(FastStep):
    """TorchBackend.step(seq, tokens, cache) -> (logits, cache), compiled; `eager` is the backend's own step."""

    kind = "compiled"

    def __init__(self, bb, eager, cfg: CompileConfig | None = None):
        self.cfg = cfg or CompileConfig.for_device(bb.device)
        super().__init__(bb, eager, self.cfg.check)
        use_disk_cache()
        if "sliding_attention" in (getattr(bb.lm.config, "layer_types", None) or []) and not hasattr(bb, "window"):
            self.give_up("its sliding-window layers have no window mask of the backbone's own")
        self.fn = torch.compile(self.forward, mode=self.cfg.mode, dynamic=None if self.cfg.dynamic else False)

    def forward(self, x, pos, masks, ks, vs, at, cols):
        view = StaticView(ks, vs, at, None if cols is None else cols.shape[0])
        out = self.bb.lm(inputs_embeds=x, position_ids=pos, attention_mask=masks, cache=view, use_cache=True,
                         return_dict=True)
        return self.bb.logits(out.last_hidden_state[:, -1]).float()

    def __call__(self, seq, tokens, cache):
        layers = getattr(cache, "layers", None)
        if self.failed or not layers or any(getattr(la, "_k", None) is None for la in layers):
            return self.eager(seq, tokens, cache)
        bb, n, filled = self.bb, cache.get_seq_length(), self.cfg.shape == "filled"
        for la in layers:
            la.reserve(n + 1, zero_tail=not filled)
        ks, vs = [la._k for la in layers], [la._v for la in layers]
        cols = torch.empty(n + 1, device=bb.device) if filled else None
        masks = step_masks(bb, seq.mask, n + 1 if filled else ks[0].shape[-2])
        if self.cfg.dynamic:
            for t in ks + vs:
                torch._dynamo.mark_dynamic(t, 2)
            for t in [cols] + list(masks.values()):
                if t is not None:
                    torch._dynamo.mark_dynamic(t, t.dim() - 1)
        x = bb.embed(torch.tensor(tokens)[:, None], None)
        pos = torch.from_numpy(np.array(seq.positions[..., -1:])).to(bb.device)  # a copy: no stride guard on L
        try:
            # freezing: compile(options=) did not freeze; the config, patched while it compiles, does
            with torch.no_grad(), inductor_config.patch(freezing=self.cfg.freezing):
                logits = self.fn(x, pos, masks, ks, vs, torch.tensor([n], device=bb.device), cols)
        except Exception as e:  # noqa: BLE001 - any compile error: say so once, decode eagerly
            self.give_up(f"the step did not compile ({type(e).__name__}: {(str(e).splitlines() or [''])[0]})")
            return self.eager(seq, tokens, cache)
        return self.finish(seq, tokens, cache, logits, n, tolerance(bb.model.dtype))
