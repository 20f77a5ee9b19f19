"""The engine an evaluation answers with: anything with answer(pil, prompt, mode, tau, max_new_tokens) -> Result
(the torch runtime's Engine, or the deploy runtime's DeployEngine for --backend onnx)."""

from __future__ import annotations

from edgevr.errors import EdgevrError
from edgevr.eval.config import EvalConfig


def engine_spec(cfg: EvalConfig):
    from edgevr.engine import EngineSpec

    return EngineSpec(backend=cfg.backend, model=cfg.model, artifact=cfg.artifact,
                      reasoner=cfg.reasoner if cfg.uses_reasoner else None, order=cfg.order, ablation=cfg.ablation,
                      pass2_layout=cfg.pass2_layout, dtype=cfg.dtype, quant=cfg.quant, seed=cfg.seed)


def torch_engine(cfg: EvalConfig, bb=None):
    """An Engine for cfg; pass bb to share one loaded backbone between several configs (edgevr ablate)."""
    from edgevr.engine import open_engine

    return open_engine(engine_spec(cfg), bb=bb)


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
    from edgevr.engine import open_engine

    return open_engine(engine_spec(cfg))
