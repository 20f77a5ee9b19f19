"""FLOPs: torch's FlopCounterMode on the executed model (attention counted densely on CPU too), and, for the
public shapes without weights (`--flops-only`), the same count with every decoder layer, vision block and the
lm_head run on the meta device.

The meta count: the model is built with its parameters on the meta device (buffers such as rotary
frequencies stay real), every element of every nn.ModuleList (the text decoder layers, the vision blocks) and
the lm_head is wrapped so that it runs on meta copies of its inputs *inside* the FlopCounterMode (shapes
only: counted, no memory, no arithmetic) and hands back its real input (or a zero-stride zero tensor of its
output's shape) to the real code around it. The rest (embedding at the tokenizer's vocabulary, patch embed,
merger, norms, the reasoner) is small and runs for real, so the loop's data-dependent control flow (token
positions, image spans, caches) is the executed one. Decoding runs exactly max_new_tokens steps (no EOS).
Exact against an executed count on the tiny presets (tests); the Qwen2.5-VL-7B accounting peaks near 1.2 GB
RSS and takes seconds."""

from __future__ import annotations

import sys
import time

from edgevr.benchlib.common import PROMPT, samples
from edgevr.benchlib import memory
from edgevr.errors import EdgevrError

_SDPA_CPU_REGISTERED = False


def register_cpu_attention_flops() -> None:
    """torch counts sdpa's CUDA kernels but not its CPU flash kernel, so on CPU attention would be counted
    only where sdpa happens to take its math path (an explicit mask, say): count every call, densely."""
    global _SDPA_CPU_REGISTERED
    if _SDPA_CPU_REGISTERED:
        return
    import torch
    from torch.utils.flop_counter import register_flop_formula, sdpa_flop_count

    @register_flop_formula(torch.ops.aten._scaled_dot_product_flash_attention_for_cpu)
    def _sdpa_cpu(query, key, value, *args, out_shape=None, **kwargs) -> int:
        return sdpa_flop_count(query, key, value)  # shapes

    _SDPA_CPU_REGISTERED = True


def count_flops(engine, images, prompts, mode: str, tau: float, max_new_tokens: int) -> float:
    """FLOPs of one call, counted by torch's FlopCounterMode on the executed model (our fused op included)."""
    from torch.utils.flop_counter import FlopCounterMode

    register_cpu_attention_flops()
    with FlopCounterMode(display=False) as fc:
        engine.answer_batch(images, prompts, mode=mode, tau=tau, max_new_tokens=max_new_tokens)
    return float(fc.get_total_flops())


def vision_kinds(name: str) -> tuple[int, int]:
    """(window-attention blocks, full-attention blocks) of a preset's vision tower."""
    from edgevr import presets

    v = presets.PRESETS[name].vision
    depth = v.get("depth", v.get("num_hidden_layers"))
    full = len(v.get("fullatt_block_indexes", [])) if "fullatt_block_indexes" in v else 0
    return depth - full, full


def _meta_wrapper():
    import torch
    from torch import nn
    from torch.utils._pytree import tree_map

    class MetaCounted(nn.Module):
        """Runs `inner` on meta copies of its floating/bool tensor arguments (integer tensors, whose values
        the layer may read, stay real); returns the real input where the output has its shape, else zeros."""

        def __init__(self, inner):
            super().__init__()
            self.inner = inner

        def __getattr__(self, name):  # attention_type, in_features, ... of the wrapped layer
            try:
                return super().__getattr__(name)
            except AttributeError:
                return getattr(self._modules["inner"], name)

        def forward(self, *args, **kwargs):
            flat = [a for a in (*args, *kwargs.values()) if torch.is_tensor(a) and a.is_floating_point()]
            first = flat[0] if flat else None
            dev = first.device if first is not None else torch.device("cpu")

            def to_meta(t):
                if torch.is_tensor(t) and t.device.type != "meta" and (t.is_floating_point() or t.dtype == torch.bool):
                    return torch.empty_like(t, device="meta")
                return t

            out = self.inner(*tree_map(to_meta, args), **tree_map(to_meta, kwargs))

            def back(t):
                if not (torch.is_tensor(t) and t.device.type == "meta"):
                    return t
                if first is not None and t.shape == first.shape and t.dtype == first.dtype:
                    return first
                return torch.zeros((), dtype=t.dtype, device=dev).expand(t.shape)  # no memory

            return tree_map(back, out)

    return MetaCounted


def shape_backbone(name: str):
    """A preset's backbone whose decoder layers, vision blocks and lm_head live on the meta device (see the
    module docstring); the real parameters are the small remainder. The vocabulary is the preset's own."""
    import torch
    from accelerate import init_empty_weights
    from torch import nn

    from edgevr import presets
    from edgevr.backbones import ADAPTERS
    from edgevr.backbones.load import build_config, build_image_processor, build_tokenizer, model_class

    if name not in presets.PRESETS:
        raise EdgevrError(f"--flops-only takes a preset ({', '.join(presets.PRESETS)})")
    p = presets.PRESETS[name]
    tok = build_tokenizer(p.kind)
    cfg = build_config(p, tok)  # embedding at the tokenizer's size: the lookup costs no FLOPs
    cfg._attn_implementation = "sdpa"
    with init_empty_weights(include_buffers=False):
        model = model_class(p.kind)(cfg).eval()
    MetaCounted = _meta_wrapper()
    wrapped = []
    for mname, mod in list(model.named_modules()):
        if isinstance(mod, nn.ModuleList):
            for i in range(len(mod)):
                mod[i] = MetaCounted(mod[i])
                wrapped.append(f"{mname}.{i}")
    lm = model.lm_head
    with torch.device("meta"):
        head = nn.Linear(lm.in_features, p.text.get("vocab_size") or len(tok), bias=lm.bias is not None)
    model.lm_head = MetaCounted(head)
    wrapped.append("lm_head")
    g = torch.Generator().manual_seed(0)
    for mname, mod in model.named_modules():
        if any(mname == w or mname.startswith(w + ".") for w in wrapped):
            continue
        for pn, par in list(mod._parameters.items()):
            if par is not None and par.device.type == "meta":
                mod._parameters[pn] = nn.Parameter(torch.randn(par.shape, generator=g) * 0.02, requires_grad=False)
    model.generation_config.eos_token_id = None  # decode exactly max_new_tokens
    model.generation_config.pad_token_id = cfg.get_text_config().pad_token_id
    bb = ADAPTERS[p.kind](model, tok, build_image_processor(p.kind, p.image), name=p.name)
    bb.eos_ids = set()
    return bb


_LAST_BUILD: dict = {}


def _module_lists(model):
    from torch import nn

    return [m for m in model.modules() if isinstance(m, nn.ModuleList)]


def real_param_bytes(module) -> int:
    return sum(q.numel() * q.element_size() for q in module.parameters() if q.device.type != "meta")


def count_flops_shapes(name: str, modes: list[str], image_size: tuple, max_new_tokens: int, tau: float,
                       reasoner: str = "random:0", batch_size: int = 1, progress: bool = False,
                       images: int = 1, pass2_layout: str = "user_turn") -> dict:
    """FLOPs per call of each mode at a preset's full shapes (see the module docstring), by mode."""
    from edgevr.engine import EngineSpec, open_engine

    t = time.perf_counter()
    say = (lambda s: print(f"flops: {s} ({time.perf_counter() - t:.1f} s, RSS {memory.proc_status('VmRSS') or 0:.0f} MB)",
                           file=sys.stderr, flush=True)) if progress else (lambda s: None)
    register_cpu_attention_flops()
    bb = shape_backbone(name)
    eng = open_engine(EngineSpec(reasoner=reasoner, pass2_layout=pass2_layout), bb=bb)
    _LAST_BUILD.update(mb=real_param_bytes(bb.model) / 2**20, on_meta=all(
        q.device.type == "meta" for lst in _module_lists(bb.model) for m in lst for q in m.parameters()),
                       layers=sum(len(lst) for lst in _module_lists(bb.model)))
    say(f"built {name} with its layers on the meta device ({real_param_bytes(bb.model) / 2**20:.0f} MB of real "
        f"weights besides the reasoner)")
    imgs, out = samples(batch_size, images, image_size), {}
    for i, m in enumerate(modes, 1):
        out[m] = count_flops(eng, imgs, [PROMPT] * batch_size, m, tau, max_new_tokens)
        say(f"[{i}/{len(modes)}] {m}: {out[m] / 1e12 / batch_size:.3f} TFLOPs/sample")
    return out


def flops_by_extrapolation(name, modes, image_size, max_new_tokens, tau, reasoner="random:0", progress=False):
    """Kept for callers of the old name: the count is now direct (count_flops_shapes), not extrapolated."""
    return count_flops_shapes(name, modes, image_size, max_new_tokens, tau, reasoner, progress=progress)


def flops_report(cfg, command: str) -> dict:
    import torch

    from edgevr import presets
    from edgevr.backbones import ADAPTERS
    from edgevr.backbones.load import shape_only_model
    from edgevr.benchlib.env import fingerprint, machine_info, software
    from edgevr.benchlib.common import SCHEMA_VERSION
    from edgevr.reasoner import ReasonerConfig, VisualReasoner

    if cfg.model not in presets.PRESETS:
        raise EdgevrError(f"--flops-only takes a preset ({', '.join(presets.PRESETS)})")
    model, kind = shape_only_model(cfg.model)
    tc, vc = model.config.get_text_config(), model.config.vision_config
    with torch.device("meta"):
        r = VisualReasoner(ReasonerConfig(kind, tc.hidden_size, vc.hidden_size, ADAPTERS[kind].slots))
    t = time.perf_counter()
    flops = count_flops_shapes(cfg.model, cfg.modes, cfg.image_size, cfg.max_new_tokens, cfg.tau, cfg.reasoner,
                               batch_size=cfg.batch_size, progress=True, images=cfg.images,
                               pass2_layout=cfg.pass2_layout or "user_turn")
    from dataclasses import asdict

    report = dict(schema_version=SCHEMA_VERSION, kind="flops", model=cfg.model, command=command,
                  machine=machine_info("cpu"), fingerprint=fingerprint("cpu"), software=software(),
                  config=asdict(cfg), method="meta-device layers inside FlopCounterMode (exact, not extrapolated)",
                  seconds=time.perf_counter() - t, peak_rss_mb=memory.proc_status('VmHWM'), real_weight_mb=_LAST_BUILD.get("mb"),
                  params=dict(backbone=sum(p.numel() for p in model.parameters()),
                              reasoner=sum(p.numel() for p in r.parameters())),
                  modes={m: dict(tflops_per_sample=f / 1e12 / cfg.batch_size) for m, f in flops.items()})
    report["layers_on_meta"] = dict(layers=_LAST_BUILD.get("layers"), all_on_meta=_LAST_BUILD.get("on_meta"))
    if "adaptive" in flops:
        report["note"] = "adaptive is counted on its pass-2 branch: the skip decision needs real weights"
    base = report["modes"].get("baseline")
    for v in report["modes"].values():
        if base:
            v["flops_vs_baseline"] = v["tflops_per_sample"] / base["tflops_per_sample"]
    return report


def flops_table(report: dict) -> str:
    p = report["params"]
    rows = [f"params: backbone {p['backbone'] / 1e9:.3f} B, reasoner {p['reasoner'] / 1e6:.1f} M "
            f"({100 * p['reasoner'] / p['backbone']:.2f} %)", "", "| mode | TFLOPs/sample | x baseline |",
            "|---|---|---|"]
    for m, r in report["modes"].items():
        rows.append(f"| {m} | {r['tflops_per_sample']:.3f} | {r.get('flops_vs_baseline', float('nan')):.3f} |")
    if report.get("seconds") is not None:
        rows.append(f"\ncounted in {report['seconds']:.1f} s, peak RSS {report.get('peak_rss_mb') or 0:.0f} MB "
                    f"({report.get('method', '')})")
    return "\n".join(rows)
