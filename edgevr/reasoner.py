"""The visual reasoner: r(z) = unmerge(sigmoid(W_g z) * W_p(Dropout(W_2 GELU(W_1 z)))), scattered onto the
encoder's patch embeddings. Kept in fp32 whatever the backbone's dtype."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields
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
        if self.cfg.no_mlp:
            return z
        m = self.wp(self.drop(self.w2(nn.functional.gelu(self.w1(z)))))
        return torch.sigmoid(self.wg(z)) * m

    def hint(self, z: torch.Tensor, patch_token: torch.Tensor, patch_slot: torch.Tensor) -> torch.Tensor:
        """(T, d) token states -> (P, vision_width) patch hints."""
        z = z.float()
        u = self.unmerge(self.tokens(z)).view(z.shape[0], self.cfg.slots, self.cfg.vision_width)
        return u[patch_token, patch_slot]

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


def load_reasoner(path: str | Path) -> VisualReasoner:
    from safetensors.torch import load_file

    d = Path(path)
    meta, weights = d / "reasoner.json", d / "reasoner.safetensors"
    if not meta.is_file() or not weights.is_file():
        raise EdgevrError(f"reasoner {path}: expected reasoner.json and reasoner.safetensors in the directory")
    try:
        raw = json.loads(meta.read_text())
        known = {f.name for f in fields(ReasonerConfig)}
        cfg = ReasonerConfig(**{k: v for k, v in raw.items() if k in known})
    except (json.JSONDecodeError, TypeError) as e:
        raise EdgevrError(f"reasoner {path}: reasoner.json is invalid ({e})") from None
    if cfg.version > FORMAT_VERSION:
        raise EdgevrError(f"reasoner {path}: format version {cfg.version} is newer than this edgevr "
                          f"({FORMAT_VERSION})")
    r = VisualReasoner(cfg)
    try:
        r.load_state_dict(load_file(str(weights)))
    except Exception as e:  # safetensors raises several types for corrupt/mismatched files
        raise EdgevrError(f"reasoner {path}: weights do not match reasoner.json ({str(e).splitlines()[0]})") \
            from None
    return r


def check_compatible(r: VisualReasoner, bb) -> None:
    c = r.cfg
    if c.backbone != bb.kind:
        raise EdgevrError(f"reasoner was built for backbone {c.backbone!r}, but the model is {bb.kind!r}")
    if (c.llm_width, c.vision_width, c.slots) != (bb.llm_width, bb.vision_width, bb.slots):
        raise EdgevrError(f"reasoner dims (llm {c.llm_width}, vision {c.vision_width}, slots {c.slots}) do not "
                          f"match the model (llm {bb.llm_width}, vision {bb.vision_width}, slots {bb.slots})")


def resolve_reasoner(spec: str | None, bb, no_mlp: bool = False) -> VisualReasoner | None:
    """'random:SEED', 'init' (untrained), a directory, or None. A directory's lora/ adapter, if any, is loaded
    into bb (bb.add_lora), so the engine runs pass 1 with it and pass 2 without."""
    if spec is None or spec == "none":
        return None
    if spec.startswith("random:"):
        try:
            seed = int(spec.split(":", 1)[1])
        except ValueError:
            raise EdgevrError(f"--reasoner {spec!r}: expected random:SEED with an integer seed") from None
        r = VisualReasoner.for_backbone(bb, no_mlp=no_mlp).randomize(seed)
    elif spec == "init":
        r = VisualReasoner.for_backbone(bb, no_mlp=no_mlp)
    else:
        r = load_reasoner(spec)
        check_compatible(r, bb)
        lora = Path(spec) / "lora"  # a stage-2 run's LoRA adapter (pass 1 only) travels with its reasoner
        if (lora / "adapter_config.json").is_file() and bb.peft_model is None:
            bb.add_lora(path=str(lora))
        if no_mlp and not r.cfg.no_mlp:
            raise EdgevrError(f"reasoner {spec} has a gated MLP; the no_mlp ablation needs one trained without")
    return r.eval()
