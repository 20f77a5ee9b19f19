"""What is trained: the reasoner (stage 1) and the LLM's LoRA adapters (stage 2), or LoRA alone (the plain+adapter
control); the backbone stays frozen."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from edgevr.errors import EdgevrError
from edgevr.train.config import TrainConfig
from edgevr.train.distributed import Dist, broadcast_params


@dataclass
class Trainable:
    bb: object
    reasoner: torch.nn.Module | None  # None: the plain+adapter control
    lora: bool

    @property
    def plain(self) -> bool:
        """The plain+adapter control: LoRA alone, trained and scored on the plain model's one pass."""
        return self.reasoner is None

    def named(self) -> dict[str, torch.nn.Parameter]:
        out = {f"reasoner.{k}": p for k, p in self.reasoner.named_parameters()} if self.reasoner is not None else {}
        if self.lora:
            out.update({f"lora.{k}": p for k, p in self.bb.model.named_parameters() if "lora_" in k})
        return out

    def params(self) -> list[torch.nn.Parameter]:
        return list(self.named().values())


def check_mode(cfg: TrainConfig) -> None:
    """One-line EdgevrError for settings the plain+adapter control cannot take (they belong to the loop)."""
    if not cfg.plain_adapter:
        return
    bad = [flag for flag, on in (("--stage 2", cfg.stage == 2), ("--no-mlp", cfg.no_mlp),
                                 ("--self-hint", cfg.self_hint), (f"--hint-max {cfg.hint_max}", cfg.hint_max > 0))
           if on]
    if bad:
        raise EdgevrError(f"--plain-adapter trains LoRA alone on the plain model (no reasoner, no second pass): it "
                          f"takes no {', '.join(bad)}")


def build_model(cfg: TrainConfig, d: Dist) -> Trainable:
    from edgevr.backbones import load_backbone
    from edgevr.reasoner import VisualReasoner

    check_mode(cfg)
    bb = load_backbone(cfg.model, dtype=cfg.dtype, seed=cfg.model_seed)
    torch.manual_seed(cfg.seed)
    reasoner = None if cfg.plain_adapter else VisualReasoner.for_backbone(
        bb, dropout=cfg.reasoner_dropout, order=cfg.order, no_mlp=cfg.no_mlp)
    if cfg.stage == 2 or cfg.plain_adapter:
        torch.manual_seed(cfg.seed + 1)
        bb.add_lora(rank=cfg.lora_rank, alpha=cfg.lora_alpha, dropout=cfg.lora_dropout)
        # peft re-derives its adapters' train/eval mode from the wrapped layer's whenever the adapter is
        # re-enabled (after pass 2), so LoRA dropout only trains with the model in train mode (as in peft's
        # own recipes; the backbones' attention dropout is 0)
        bb.model.train()
    elif cfg.stage != 1:
        raise EdgevrError(f"--stage must be 1 or 2, got {cfg.stage}")
    bb.model.to(d.device)
    if reasoner is not None:
        reasoner.to(d.device).train()
    t = Trainable(bb, reasoner, cfg.stage == 2 or cfg.plain_adapter)
    broadcast_params(t.params(), d)
    return t


def autocast(cfg: TrainConfig, device: torch.device):
    if cfg.amp not in ("auto", "bf16", "off"):
        raise EdgevrError(f"--amp must be auto, bf16 or off, got {cfg.amp!r}")
    use = cfg.amp == "bf16" or (cfg.amp == "auto" and device.type == "cuda" and torch.cuda.is_bf16_supported())
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=use)
