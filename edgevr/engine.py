"""The front door: `open_engine(EngineSpec)` is the one place that turns (model or artifact, backend, device,
dtype, quant, reasoner, order, ablation, pass-2 layout, frame cache, threads) into an engine over the loop driver:
the torch runtime's Engine (edgevr.runtime) or the deploy runtime's DeployEngine (edgevr.deploy). `run`, the
Session (serve, the dora node), eval, bench and the export gate build their engines here. Torch-free at import.

Both engines answer with answer(image, prompt, mode, tau, max_new_tokens, ...) / answer_batch(...) -> Result, run
the same Driver (`engine.driver`), and describe() what they resolved to (backend, model, reasoner, layout)."""

from __future__ import annotations

from dataclasses import dataclass

from edgevr.constants import BACKENDS, DECODES, DEFAULT_MODEL, DTYPES, TORCH_QUANTS
from edgevr.errors import EdgevrError
from edgevr.sequence import ABLATIONS, ORDERS, PASS2_LAYOUTS


@dataclass(frozen=True)
class EngineSpec:
    """What an engine is made of, checked once when it is made. For the onnx backend the artifact fixes the model,
    its reasoner and weights: a torch-only setting other than its default is refused by name, and so is an order,
    ablation or layout other than the artifact's own."""

    backend: str = "torch"
    model: str = DEFAULT_MODEL  # torch: a preset, a shipped model or a checkpoint directory
    artifact: str | None = None  # onnx: an `edgevr export` directory
    reasoner: str | None = "auto"  # a directory, random:SEED, init, none/None or auto (edgevr.reasoner)
    order: str = "image_first"
    ablation: str | None = None
    pass2_layout: str | None = None  # None: user_turn (torch), the artifact's own (onnx)
    dtype: str = "fp32"
    quant: str = "none"
    seed: int = 0  # weights of a random preset
    device: str = "cpu"
    threads: int = 0  # intra-op threads (torch: process-wide torch.set_num_threads); 0 = the library's default
    cache_mb: float = 0  # the exact frame cache (edgevr.framecache); 0 = none
    keep_logits: bool = False
    check_hashes: bool = True  # onnx: verify every file's sha256 at load
    decode: str = "eager"  # torch: the decode step; compiled (edgevr.compiled), native (edgevr.nativestep)

    def __post_init__(self):
        def one_of(name, value, allowed, null=False):
            if not (value is None and null) and value not in allowed:
                raise EdgevrError(f"unknown {name} {value!r}; use one of {', '.join(str(a) for a in allowed)}")

        one_of("backend", self.backend, BACKENDS)
        one_of("order", self.order, ORDERS)
        one_of("ablation", self.ablation, ABLATIONS, null=True)
        one_of("pass-2 layout", self.pass2_layout, PASS2_LAYOUTS, null=True)
        one_of("dtype", self.dtype, DTYPES)
        one_of("quant", self.quant, TORCH_QUANTS)
        one_of("decode step", self.decode, DECODES)
        if self.threads < 0 or self.cache_mb < 0:
            raise EdgevrError("threads and cache_mb must be >= 0")
        if self.backend == "onnx" and self.artifact is None:
            raise EdgevrError("--backend onnx needs --artifact DIR (make one with `edgevr export`)")


def open_engine(spec: EngineSpec, bb=None, reasoner=None, frame_cache=None):
    """The engine `spec` describes. bb / reasoner (torch only): an already loaded backbone and reasoner object to
    share (ablation rows, the export gate, several reasoners in one server), instead of loading spec.model and
    resolving spec.reasoner. frame_cache: an existing one to share (its keys keep each engine's work apart), instead
    of a new one of spec.cache_mb."""
    from edgevr.framecache import FrameCache

    cache = frame_cache if frame_cache is not None else FrameCache.from_mb(spec.cache_mb)
    if spec.backend == "onnx":
        from edgevr.deploy import DeployEngine, load_manifest
        from edgevr.deploy.artifact import refuse_torch_flags

        if spec.decode != "eager":
            raise EdgevrError(f"--backend onnx runs the artifact as it was exported: --decode {spec.decode} cannot "
                              "apply to it (an fp32 artifact decodes on the native kernel by itself, a quantised one "
                              "on its decoder_step.onnx; use --backend torch to choose)")
        refuse_torch_flags(load_manifest(spec.artifact, check_hashes=False), model=spec.model,
                           reasoner=spec.reasoner, dtype=spec.dtype, quant=spec.quant, seed=spec.seed,
                           order=spec.order, ablation=spec.ablation)
        eng = DeployEngine(spec.artifact, device=spec.device, threads=spec.threads, keep_logits=spec.keep_logits,
                           check_hashes=spec.check_hashes, frame_cache=cache, pass2_layout=spec.pass2_layout)
        if spec.device != "cuda":
            import logging

            for text, changes_answers in eng.notes:  # a speed hint stays in describe(); this, one stderr line
                if changes_answers:
                    logging.getLogger("edgevr").warning(text)
        return eng
    import torch

    from edgevr.runtime import Engine

    if spec.threads:
        torch.set_num_threads(spec.threads)
    layout = spec.pass2_layout or "user_turn"
    if bb is None:
        return Engine.load(spec.model, reasoner=spec.reasoner, dtype=spec.dtype, order=spec.order,
                           ablation=spec.ablation, quant=spec.quant, seed=spec.seed, device=spec.device,
                           frame_cache=cache, pass2_layout=layout, keep_logits=spec.keep_logits,
                           decode=spec.decode)
    if reasoner is None and spec.reasoner is not None and spec.ablation != "duplicate_image":
        from edgevr.reasoner import resolve_reasoner

        reasoner = resolve_reasoner(spec.reasoner, bb, no_mlp=spec.ablation == "no_mlp", order=spec.order)
    return Engine(bb, reasoner, spec.order, spec.ablation, keep_logits=spec.keep_logits, frame_cache=cache,
                  pass2_layout=layout, decode=spec.decode)
