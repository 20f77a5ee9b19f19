"""The engine an evaluation answers with: anything with answer(pil, prompt, mode, tau, max_new_tokens) -> Result
(the torch runtime's Engine, or the deploy runtime's DeployEngine for --backend onnx)."""

from __future__ import annotations

from edgevr.errors import EdgevrError
from edgevr.eval.config import EvalConfig


def torch_engine(cfg: EvalConfig, bb=None):
    """An Engine for cfg; pass bb to share one loaded backbone between several configs (edgevr ablate)."""
    from edgevr.backbones import load_backbone
    from edgevr.reasoner import resolve_reasoner
    from edgevr.runtime import Engine

    if bb is None:
        bb = load_backbone(cfg.model, dtype=cfg.dtype, seed=cfg.seed, quant=cfg.quant)
    spec = cfg.reasoner if cfg.uses_reasoner else None
    return Engine(bb, resolve_reasoner(spec, bb, no_mlp=cfg.ablation == "no_mlp", order=cfg.order), cfg.order,
                  cfg.ablation, pass2_layout=cfg.pass2_layout or "user_turn")


def adopt_artifact_layout(cfg: EvalConfig) -> None:
    """An artifact has its order, pass-2 layout and ablation built in: the run takes them (and refuses other
    explicit ones)."""
    from edgevr.deploy import load_manifest
    from edgevr.deploy.artifact import artifact_layout

    m = load_manifest(cfg.artifact, check_hashes=False)
    order, ablation = m.get("order", "image_first"), m.get("ablation")
    if (cfg.order != "image_first" and cfg.order != order) or (cfg.ablation and cfg.ablation != ablation):
        raise EdgevrError(f"{cfg.artifact} was exported with order {order}, ablation {ablation}; re-export it for "
                          f"order {cfg.order}, ablation {cfg.ablation}")
    cfg.order, cfg.ablation = order, ablation
    cfg.pass2_layout = artifact_layout(m, cfg.pass2_layout)


def check_new_tokens(engine, n: int) -> None:
    """A one-line EdgevrError when n new tokens cannot fit the engine's context (the torch Engine or the
    deploy runtime's DeployEngine); the prompt's own length is checked when its plan is built."""
    text = getattr(getattr(engine, "backend", None), "text", None) or getattr(engine, "text", None)
    limit = getattr(text, "max_positions", None)
    if isinstance(limit, int) and n >= limit:
        raise EdgevrError(f"--max-new-tokens {n} does not fit the model's context of {limit} positions")


def load_engine(cfg: EvalConfig):
    engine = _load_engine(cfg)
    check_new_tokens(engine, cfg.max_new_tokens)
    return engine


def _load_engine(cfg: EvalConfig):
    if cfg.backend == "onnx":
        try:
            from edgevr.deploy import DeployEngine
        except ModuleNotFoundError as e:
            if e.name != "edgevr.deploy":
                raise
            raise EdgevrError("--backend onnx: edgevr.deploy is not part of this install") from None
        return DeployEngine(cfg.artifact)
    return torch_engine(cfg)
