"""The visual reasoner: r(z) = unmerge(sigmoid(W_g z) * W_p(Dropout(W_2 GELU(W_1 z)))), scattered onto the
encoder's patch embeddings. Kept in fp32 whatever the backbone's dtype."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from torch import nn

from edgevr import kernels  # registers the fused op and its FLOP formula before any FlopCounterMode opens
from edgevr.errors import EdgevrError

FORMAT_VERSION = 1


@dataclass
class ReasonerConfig:
    backbone: str  # backbone kind the hint is laid out for
    llm_width: int  # d
    vision_width: int  # encoder width at the patch-embedding output
    slots: int  # unmerger outputs per token: 4 (2x2 reshape) or 1 (replicate)
    hidden: int = 0  # 2d when 0
    dropout: float = 0.1
    no_mlp: bool = False  # ablation: unmerger only
    order: str = "image_first"
    version: int = FORMAT_VERSION

    def __post_init__(self):
        self.hidden = self.hidden or 2 * self.llm_width


class VisualReasoner(nn.Module):
    """Untrained init: the unmerger is zero, so the loop starts exactly at "no hint" and the gated MLP gets
    gradient from the first step on through the unmerger (the LoRA-B trick). `randomize(seed)` gives a
    seeded non-zero hint for tests and benchmarks."""

    def __init__(self, cfg: ReasonerConfig):
        super().__init__()
        self.cfg = cfg
        d, h = cfg.llm_width, cfg.hidden
        self.w1, self.w2, self.wp, self.wg = nn.Linear(d, h), nn.Linear(h, h), nn.Linear(h, d), nn.Linear(d, d)
        self.drop = nn.Dropout(cfg.dropout)
        self.unmerge = nn.Linear(d, cfg.slots * cfg.vision_width)
        nn.init.zeros_(self.unmerge.weight)
        nn.init.zeros_(self.unmerge.bias)

    @classmethod
    def for_backbone(cls, bb, **kw) -> "VisualReasoner":
        return cls(ReasonerConfig(bb.kind, bb.llm_width, bb.vision_width, bb.slots, **kw))

    def randomize(self, seed: int) -> "VisualReasoner":
        g = torch.Generator().manual_seed(seed)
        with torch.no_grad():
            for lin in (self.w1, self.w2, self.wp, self.wg, self.unmerge):
                bound = lin.in_features ** -0.5
                lin.weight.uniform_(-bound, bound, generator=g)
                lin.bias.uniform_(-bound, bound, generator=g)
        return self

    def tokens(self, z: torch.Tensor) -> torch.Tensor:
        """Gated MLP over LLM image-token states: (T, d) -> (T, d)."""
        return kernels.gated_mlp(z, *(p for lin in (self.w1, self.w2, self.wp, self.wg) for p in (lin.weight, lin.bias)),
                                 no_mlp=self.cfg.no_mlp, drop=self.drop)

    def hint(self, z: torch.Tensor, patch_token: torch.Tensor, patch_slot: torch.Tensor) -> torch.Tensor:
        """(T, d) token states -> (P, vision_width) patch hints."""
        z = z.float()
        return kernels.unmerge_hint(self.tokens(z), self.unmerge.weight, self.unmerge.bias, patch_token, patch_slot,
                                    self.cfg.vision_width)

    def add_hint(self, z, patch_embeds, patch_token, patch_slot) -> torch.Tensor:
        """patch_embeds + hint, in the patch embeddings' dtype. Inference (eval, no grad) on CPU or CUDA runs the
        fused op (edgevr._C / edgevr._C_cuda) in fp32 on the weights in place; anything else the module."""
        if not self.training and not torch.is_grad_enabled():
            z32, pe32, w = z.float(), patch_embeds.float(), self.weights()
            if kernels.can_fuse(z32, pe32, w):
                out = kernels.fused_reasoner(z32, w, patch_token, patch_slot, pe32, no_mlp=self.cfg.no_mlp)
                return out.to(patch_embeds.dtype)
        return (patch_embeds.float() + self.hint(z, patch_token, patch_slot)).to(patch_embeds.dtype)

    def weights(self) -> dict[str, torch.Tensor]:
        """The kernel's view of the weights (w1, b1, ..., wu, bu: detached, sharing memory with the parameters),
        built once and reused until a parameter is replaced, moved (`.to`) or changed in place (its version
        counter moves, as an optimizer step does)."""
        lins = dict(w1=self.w1, w2=self.w2, wp=self.wp, wg=self.wg, wu=self.unmerge)
        key = tuple((id(p), p._version, p.data_ptr(), p.device) for lin in lins.values() for p in (lin.weight, lin.bias))
        cached = getattr(self, "_packed", None)
        if cached is None or cached[0] != key:
            out = {}
            for k, lin in lins.items():
                out[k] = lin.weight.detach()
                out["b" + k[1:]] = lin.bias.detach()
            self._packed = cached = (key, out)
        return dict(cached[1])

    # --- files ---------------------------------------------------------------------------------------------
    def save(self, out_dir: str | Path) -> Path:
        from safetensors.torch import save_file

        d = Path(out_dir)
        d.mkdir(parents=True, exist_ok=True)
        state = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}
        save_file(state, str(d / "reasoner.safetensors"))
        (d / "reasoner.json").write_text(json.dumps(asdict(self.cfg), indent=2) + "\n")
        return d


MAX_WIDTH = 1 << 16  # far above any real model's width; bounds what a reasoner.json can make us allocate
_REQUIRED = ("backbone", "llm_width", "vision_width", "slots")


def _config_from_json(raw, path) -> ReasonerConfig:
    """ReasonerConfig from reasoner.json, every value type- and range-checked (one-line EdgevrError)."""
    from edgevr.backbones import ADAPTERS
    from edgevr.sequence import ORDERS

    def bad(key, problem):
        raise EdgevrError(f"reasoner {path}: reasoner.json {key} {problem}")

    if not isinstance(raw, dict):
        raise EdgevrError(f"reasoner {path}: reasoner.json must be a JSON object, got {type(raw).__name__}")
    version = raw.get("version", FORMAT_VERSION)
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        bad("version", f"must be a positive integer, got {version!r}")
    if version > FORMAT_VERSION:
        raise EdgevrError(f"reasoner {path}: format version {version} is newer than this edgevr "
                          f"({FORMAT_VERSION})")
    for key in _REQUIRED:
        if key not in raw:
            bad(key, "is missing")
    if raw["backbone"] not in ADAPTERS:
        bad("backbone", f"{raw['backbone']!r} is not a known backbone ({', '.join(ADAPTERS)})")

    def integer(key, lo, hi):
        v = raw.get(key)
        if isinstance(v, bool) or not isinstance(v, int):
            bad(key, f"must be an integer, got {v!r}")
        if not lo <= v <= hi:
            bad(key, f"must be in [{lo}, {hi}], got {v}")
        return v

    kw = dict(backbone=raw["backbone"], llm_width=integer("llm_width", 1, MAX_WIDTH),
              vision_width=integer("vision_width", 1, MAX_WIDTH), slots=integer("slots", 1, 64), version=version)
    if "hidden" in raw:
        kw["hidden"] = integer("hidden", 0, 4 * MAX_WIDTH)  # 0: 2 * llm_width
    if "dropout" in raw:
        v = raw["dropout"]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v < 1:
            bad("dropout", f"must be a number in [0, 1), got {v!r}")
        kw["dropout"] = float(v)
    if "no_mlp" in raw:
        if not isinstance(raw["no_mlp"], bool):
            bad("no_mlp", f"must be true or false, got {raw['no_mlp']!r}")
        kw["no_mlp"] = raw["no_mlp"]
    if "order" in raw:
        if raw["order"] not in ORDERS:
            bad("order", f"must be one of {', '.join(ORDERS)}, got {raw['order']!r}")
        kw["order"] = raw["order"]
    return ReasonerConfig(**kw)


def _expected_shapes(c: ReasonerConfig) -> dict[str, tuple[int, ...]]:
    d, h, n = c.llm_width, c.hidden, c.slots * c.vision_width
    out = {}
    for name, (o, i) in dict(w1=(h, d), w2=(h, h), wp=(d, h), wg=(d, d), unmerge=(n, d)).items():
        out[f"{name}.weight"], out[f"{name}.bias"] = (o, i), (o,)
    return out


def load_reasoner(path: str | Path) -> VisualReasoner:
    """A saved reasoner directory: reasoner.json checked value by value, reasoner.safetensors checked against it
    (names, shapes, finiteness) before anything is allocated. Every problem is a one-line EdgevrError."""
    from safetensors import safe_open

    from edgevr.checks import nonfinite_tensor

    d = Path(path)
    meta, weights = d / "reasoner.json", d / "reasoner.safetensors"
    if not meta.is_file() or not weights.is_file():
        raise EdgevrError(f"reasoner {path}: expected reasoner.json and reasoner.safetensors in the directory")
    try:
        raw = json.loads(meta.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, ValueError, OSError) as e:
        raise EdgevrError(f"reasoner {path}: reasoner.json is invalid ({' '.join(str(e).split())})") from None
    cfg = _config_from_json(raw, path)
    want = _expected_shapes(cfg)
    try:
        with safe_open(str(weights), framework="pt") as f:
            shapes = {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
            if set(shapes) != set(want) or any(shapes[k] != want[k] for k in want):
                diff = sorted(set(want) ^ set(shapes)) or [k for k in sorted(want) if shapes[k] != want[k]]
                k = diff[0]
                raise EdgevrError(f"reasoner {path}: weights do not match reasoner.json ({k}: file "
                                  f"{shapes.get(k, 'absent')}, reasoner.json {want.get(k, 'absent')})")
            state = {k: f.get_tensor(k) for k in want}
    except EdgevrError:
        raise
    except Exception as e:  # SafetensorError for truncated/garbage files
        raise EdgevrError(f"reasoner {path}: reasoner.safetensors is not a valid safetensors file "
                          f"({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
    bad = [k for k, t in state.items() if not t.is_floating_point()]
    if bad:
        raise EdgevrError(f"reasoner {path}: tensor {bad[0]} is {state[bad[0]].dtype}, not floating point")
    bad = nonfinite_tensor(state.items())
    if bad:
        raise EdgevrError(f"reasoner {path}: tensor {bad} has NaN or infinite values")
    r = VisualReasoner(cfg)
    r.load_state_dict({k: v.float() for k, v in state.items()})
    return r


def check_compatible(r: VisualReasoner, bb) -> None:
    c = r.cfg
    if c.backbone != bb.kind:
        raise EdgevrError(f"reasoner was built for backbone {c.backbone!r}, but the model is {bb.kind!r}")
    if (c.llm_width, c.vision_width, c.slots) != (bb.llm_width, bb.vision_width, bb.slots):
        raise EdgevrError(f"reasoner dims (llm {c.llm_width}, vision {c.vision_width}, slots {c.slots}) do not "
                          f"match the model (llm {bb.llm_width}, vision {bb.vision_width}, slots {bb.slots})")


MAX_SEED = (1 << 64) - 1  # torch.Generator.manual_seed's range


def resolve_reasoner(spec: str | None, bb, no_mlp: bool | None = None,
                     order: str | None = None) -> VisualReasoner | None:
    """'auto' (random:0 for a preset, an error for a checkpoint), 'random:SEED', 'init' (untrained), a directory,
    or None. A directory's lora/ adapter, if any, is checked
    (edgevr.checks.check_adapter_dir) and loaded into bb (bb.add_lora), so the engine runs pass 1 with it and pass 2
    without.
    no_mlp: whether the no_mlp ablation is on (None: don't check). A directory's reasoner must agree: one
    trained without the MLP is refused without the ablation, and one with an MLP under it.
    order: the engine's order (None: don't check); a directory's reasoner trained for another order is refused.
    Everything is checked before bb is changed."""
    from edgevr.sequence import ORDERS

    if spec == "auto":  # a shipped model's own trained reasoner; random:0 for a random preset; never for real weights
        from edgevr.presets import PRESETS, SHIPPED, shipped_reasoner

        if bb.name in SHIPPED:
            shipped = shipped_reasoner(bb.name, order or "image_first", no_mlp=bool(no_mlp))
            if shipped is None:
                raise EdgevrError(f"model {bb.name} ships no trained {'no-MLP ' if no_mlp else ''}reasoner for order "
                                  f"{order or 'image_first'}; pass --reasoner DIR, "
                                  f"or say --reasoner random:SEED, init or none explicitly")
            spec = str(shipped)
        elif bb.name not in PRESETS:
            raise EdgevrError(f"model {bb.name} is a checkpoint: pass --reasoner DIR (a trained reasoner), or say "
                              f"--reasoner random:SEED, init or none explicitly")
        else:
            spec = "random:0"
    if order is not None and order not in ORDERS:
        raise EdgevrError(f"unknown order {order!r}; use one of {', '.join(ORDERS)}")
    if spec is None or spec == "none":
        return None
    if not isinstance(spec, str) or not spec.strip():
        raise EdgevrError(f"--reasoner {spec!r}: expected a reasoner directory, random:SEED, init or none")
    kw = dict(no_mlp=bool(no_mlp), order=order or "image_first")
    if spec.startswith("random:"):
        text = spec.split(":", 1)[1].strip()
        if not text.isascii() or not text.isdigit() or len(text) > 20 or int(text) > MAX_SEED:
            raise EdgevrError(f"--reasoner {spec!r}: expected random:SEED with an integer seed in [0, 2^64)")
        r = VisualReasoner.for_backbone(bb, **kw).randomize(int(text))
    elif spec == "init":
        r = VisualReasoner.for_backbone(bb, **kw)
    else:
        if spec.startswith("random") and not Path(spec).exists():
            raise EdgevrError(f"--reasoner {spec!r}: expected random:SEED with an integer seed in [0, 2^64)")
        r = load_reasoner(spec)
        check_compatible(r, bb)
        if no_mlp is True and not r.cfg.no_mlp:
            raise EdgevrError(f"reasoner {spec} has a gated MLP; the no_mlp ablation needs one trained without")
        if no_mlp is False and r.cfg.no_mlp:
            raise EdgevrError(f"reasoner {spec} was trained without the gated MLP (reasoner.json no_mlp: true); "
                              f"use it with --ablation no_mlp")
        if order is not None and r.cfg.order != order:
            raise EdgevrError(f"reasoner {spec} was trained for order {r.cfg.order}, but the run uses {order}; "
                              f"pass --order {r.cfg.order} or a reasoner trained for {order}")
        lora = Path(spec) / "lora"  # a stage-2 run's LoRA adapter (pass 1 only) travels with its reasoner
        if lora.exists() and bb.peft_model is None:
            from edgevr.checks import check_adapter_dir

            check_adapter_dir(lora)
            bb.add_lora(path=str(lora))
    r.source = spec  # what it resolved to: a directory, random:SEED or init
    return r.eval()
