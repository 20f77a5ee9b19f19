"""`edgevr sweep` and `edgevr merge`: the paper's learning-rate sweep (log-spaced lrs, each trained and scored
on the validation set) and the linear interpolation of the best two reasoner (and LoRA) directories."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from contextlib import nullcontext
from dataclasses import asdict
from pathlib import Path

from edgevr.errors import EdgevrError
from edgevr.files import atomic_dir, lock_dir, write_json
from edgevr.train.config import SweepConfig, TrainConfig
from edgevr.train.data import Examples, resolve_data
from edgevr.train.distributed import setup_dist
from edgevr.train.metrics import eval_loss, mcq_accuracy
from edgevr.train.plots import plot_loss_curves
from edgevr.train.trainer import train

LORA_KEYS = ("r", "lora_alpha", "target_modules")  # adapter settings that must agree for a merge


def merge(a: str, b: str, out: str, alpha: float = 0.5) -> Path:
    """out = alpha * A + (1 - alpha) * B over the reasoner weights and, when both have one, the LoRA adapter."""
    from safetensors.torch import load_file, save_file

    from edgevr.reasoner import load_reasoner

    ra, rb = load_reasoner(a), load_reasoner(b)
    if asdict(ra.cfg) | {"dropout": 0} != asdict(rb.cfg) | {"dropout": 0}:
        raise EdgevrError(f"merge: {a} and {b} have different reasoner configs")
    sa, sb = ra.state_dict(), rb.state_dict()
    ra.load_state_dict({k: alpha * sa[k] + (1 - alpha) * sb[k] for k in sa})
    la, lb = Path(a) / "lora", Path(b) / "lora"
    if la.is_dir() != lb.is_dir():
        raise EdgevrError(f"merge: only one of {a} and {b} has a LoRA adapter")
    if la.is_dir():
        ca, cb = (json.loads((p / "adapter_config.json").read_text()) for p in (la, lb))
        if {k: ca.get(k) for k in LORA_KEYS} != {k: cb.get(k) for k in LORA_KEYS}:
            raise EdgevrError(f"merge: the LoRA adapters of {a} and {b} differ in rank, alpha or targets")
        wa, wb = (load_file(str(p / "adapter_model.safetensors")) for p in (la, lb))
        if set(wa) != set(wb):
            raise EdgevrError(f"merge: the LoRA adapters of {a} and {b} have different tensors")
    info = json.loads((Path(a) / "train.json").read_text()) if (Path(a) / "train.json").is_file() else {}
    with atomic_dir(out) as tmp:
        ra.save(tmp)
        if la.is_dir():
            (tmp / "lora").mkdir()
            shutil.copy(la / "adapter_config.json", tmp / "lora" / "adapter_config.json")
            save_file({k: (alpha * wa[k].float() + (1 - alpha) * wb[k].float()).to(wa[k].dtype).contiguous()
                       for k in wa}, str(tmp / "lora" / "adapter_model.safetensors"), metadata={"format": "pt"})
        write_json(tmp / "train.json", {**{k: info[k] for k in ("model", "model_seed", "stage") if k in info},
                                        "merged": {"a": str(a), "b": str(b), "alpha": alpha}})
    return Path(out)


def sweep_lrs(s: SweepConfig) -> list[float]:
    if s.n_lrs == 1:
        return [s.lr_min]
    lo, hi = math.log10(s.lr_min), math.log10(s.lr_max)
    return [10 ** (lo + (hi - lo) * i / (s.n_lrs - 1)) for i in range(s.n_lrs)]


def sweep(cfg: TrainConfig, s: SweepConfig) -> dict:
    """One run per lr under OUT/runs/, the top s.top merged into OUT/merged; writes sweep.md/json + curves."""
    if s.lr_min > s.lr_max:
        raise EdgevrError(f"sweep: --lr-min {s.lr_min} is above --lr-max {s.lr_max}")
    if s.score not in ("val_loss", "mcq"):
        raise EdgevrError(f"sweep: --score must be val_loss or mcq, got {s.score!r}")
    if cfg.plain_adapter:
        raise EdgevrError("sweep: --plain-adapter trains no reasoner to merge; training/mini/plain_adapter.py sweeps "
                          "the control's learning rate")
    d = setup_dist()
    with lock_dir(cfg.out) if d.main else nullcontext():
        d.barrier()
        return _sweep(cfg, s, d, Path(cfg.out))


def _sweep(cfg: TrainConfig, s: SweepConfig, d, out: Path) -> dict:
    data, val = resolve_data(cfg, d)
    if not val:
        raise EdgevrError("sweep: needs a validation set (--val-data), or --data synthetic")
    mcq = cfg.mcq_eval or (16 if s.score == "mcq" else 0)
    runs = []
    for i, lr in enumerate(sweep_lrs(s)):
        run_cfg = dataclasses.replace(cfg, lr=lr, out=str(out / "runs" / f"lr{i}_{lr:.2e}"), data=",".join(data),
                                      val_data=val, mcq_eval=mcq)
        summary = _finished(run_cfg) or train(run_cfg)
        runs.append(dict(lr=lr, dir=run_cfg.out, val_loss=summary.get("val_loss"),
                         val_mcq_acc=summary.get("val_mcq_acc"), train_loss=summary["final"].get("loss")))
    result = dict(runs=runs)
    if d.main:
        key = (lambda r: (-(r["val_mcq_acc"] or 0), r["val_loss"])) if s.score == "mcq" else \
            (lambda r: r["val_loss"])
        best = sorted(runs, key=key)[:s.top]
        merged = out / "merged"
        if len(best) >= 2:
            merge(str(Path(best[0]["dir"]) / "reasoner"), str(Path(best[1]["dir"]) / "reasoner"), str(merged),
                  s.alpha)
        else:
            shutil.copytree(Path(best[0]["dir"]) / "reasoner", merged, dirs_exist_ok=True)
        result.update(best=[r["lr"] for r in best], merged=str(merged), **score_dir(cfg, str(merged), val, mcq))
        (out / "sweep.md").write_text(sweep_table(runs, result))
        write_json(out / "sweep.json", result)
        plot_loss_curves(runs, out / "loss_curves.png")
    d.barrier()
    return result


def _finished(run_cfg: TrainConfig) -> dict | None:
    """The summary of a run of exactly this configuration that already finished (a sweep continued after an
    interruption re-trains only what did not finish), or None."""
    d = Path(run_cfg.out)
    try:
        summary = json.loads((d / "summary.json").read_text())
        done = json.loads((d / "reasoner" / "train.json").read_text())["config"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    want = json.loads(json.dumps({k: v for k, v in asdict(run_cfg).items() if k not in ("out", "resume", "progress")}))
    default = json.loads(json.dumps(asdict(TrainConfig())))  # a field newer than the run: its default then
    return summary if all(done.get(k, default[k]) == v for k, v in want.items()) else None


def score_dir(cfg: TrainConfig, reasoner_dir: str, val: str, mcq: int) -> dict:
    """Validation loss (and MCQ accuracy) of a saved reasoner directory, on a fresh backbone."""
    from edgevr.backbones import load_backbone
    from edgevr.datasets import read_train
    from edgevr.reasoner import resolve_reasoner

    bb = load_backbone(cfg.model, dtype=cfg.dtype, seed=cfg.model_seed)
    reasoner = resolve_reasoner(reasoner_dir, bb, order=cfg.order)
    device = next(bb.model.parameters()).device
    reasoner.to(device)
    ex = Examples(bb, read_train(val, image_root=cfg.image_root, skip_bad=cfg.skip_bad).records, cfg, device)
    res = {"merged_val_loss": eval_loss(bb, reasoner, ex, cfg.batch_size, max_batches=cfg.val_batches)}
    if mcq:
        res["merged_val_mcq_acc"] = mcq_accuracy(bb, reasoner, cfg.mcq_data or val, mcq, cfg.image_height,
                                                 order=cfg.order, max_new_tokens=cfg.mcq_tokens,
                                                 pass2_layout=cfg.pass2_layout)
    return res


def sweep_table(runs: list[dict], result: dict) -> str:
    fmt = (lambda v: "-" if v is None else f"{v:.4f}")
    lines = ["| lr | train loss | val loss | val MCQ acc | kept |", "|---|---|---|---|---|"]
    for r in runs:
        lines.append(f"| {r['lr']:.2e} | {fmt(r['train_loss'])} | {fmt(r['val_loss'])} | {fmt(r['val_mcq_acc'])} "
                     f"| {'yes' if r['lr'] in result['best'] else ''} |")
    lines.append(f"| merged (alpha) | | {fmt(result.get('merged_val_loss'))} | "
                 f"{fmt(result.get('merged_val_mcq_acc'))} | |")
    return "\n".join(lines) + "\n"
