"""The plain + adapter control of issue 27: the plain model (no loop) given extra task training with as many trainable
parameters as the shipped reasoner, on the reasoner's own stage-1 rows. LoRA on every linear of the LM, its rank the
one whose parameter count is closest to the reasoner's, trained on the plain model's one-pass loss by the package's
trainer (`edgevr train --plain-adapter`). The learning rate is picked by short runs scored by the validation loss (the
stage-1 validation rows, never the test split), then trained for the recipe's stage-1 steps, batch and warmup.

    python training/mini/plain_adapter.py --out runs/plain-adapter [--model mini-social] [--threads 1]
    python training/mini/plain_adapter.py --out /tmp/pa --model tiny-qwen2.5-vl --budget tiny    # the test

Writes OUT/data (the recipe's scenes), OUT/sweep/lr* (the short runs), OUT/best (the full run; OUT/best/model is the
merged checkpoint --model loads) and OUT/result.json (parameter counts, per-lr validation losses, the chosen lr, the
final and the untrained validation loss, walls, machine). Every run resumes where an interrupted one stopped.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import re
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import train as recipe  # noqa: E402  (the mini recipe: its data and settings)


def count(module) -> int:
    return sum(p.numel() for p in module.parameters())


def reasoner_params(model: str, reasoner: str | None, bb) -> tuple[int, str]:
    """(parameter count, where it came from): --reasoner DIR, else the model's own reasoner/ (shipped or a
    directory's), else a fresh VisualReasoner for a preset (what stage 1 would train)."""
    from edgevr.presets import PRESETS, SHIPPED, shipped_dir
    from edgevr.reasoner import VisualReasoner, load_reasoner

    own = shipped_dir(model) / "reasoner" if model in SHIPPED else Path(model) / "reasoner"
    if reasoner is None and (own / "reasoner.json").is_file():
        reasoner = str(own)
    if reasoner is not None:
        return count(load_reasoner(reasoner)), reasoner
    if model not in PRESETS:
        raise SystemExit(f"plain_adapter: {model} has no reasoner/ to match; pass --reasoner DIR")
    return count(VisualReasoner.for_backbone(bb)), f"VisualReasoner.for_backbone({model})"


def lora_params_per_rank(bb) -> int:
    """LoRA parameters per unit of rank: in + out features of every linear bb.add_lora wraps (LORA_TARGETS, which
    peft matches in full); the trainer's count of the rank chosen is checked against it."""
    from torch import nn

    from edgevr.backbones import LORA_TARGETS

    return sum(m.in_features + m.out_features for name, m in bb.model.named_modules()
               if isinstance(m, nn.Linear) and re.fullmatch(LORA_TARGETS, name))


def plain_val_loss(bb, val: Path) -> float:
    """The untrained plain model's validation loss (its one pass, no adapter)."""
    from edgevr.datasets import read_train_files
    from edgevr.train import Examples, eval_loss

    ex = Examples(bb, read_train_files([val]).records, recipe.train_config(), cache=64)
    return eval_loss(bb, None, ex, batch_size=8, plain=True)


def run(cfg):
    from edgevr.train import train

    return train(dataclasses.replace(cfg, resume=(Path(cfg.out) / "checkpoints").is_dir()))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--model", default="mini-social", help="a shipped model, a preset or a checkpoint directory")
    ap.add_argument("--reasoner", default=None, help="the reasoner whose parameter count LoRA matches (default: the "
                    "model's reasoner/; for a preset, a fresh one)")
    ap.add_argument("--budget", default="v2", choices=sorted(recipe.BUDGETS),
                    help="the recipe budget whose stage-1 rows, steps and batch the control gets (v2: the shipped "
                         "model's)")
    ap.add_argument("--lrs", default="1e-4,3e-4,1e-3", help="learning rates of the short runs, comma-separated")
    ap.add_argument("--short-steps", type=int, default=100, help="steps of each short run")
    ap.add_argument("--steps", type=int, default=0, help="steps of the full run (0: the budget's stage-1 steps)")
    ap.add_argument("--lora-alpha", type=int, default=0, help="0: 4 x rank (the trainer's default ratio, 32 / 8)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    import torch

    from edgevr.backbones import load_backbone
    from edgevr.benchlib.env import machine_info

    torch.set_num_threads(args.threads)
    lrs = [float(x) for x in args.lrs.split(",") if x.strip()]
    if not lrs or not all(math.isfinite(lr) and lr > 0 for lr in lrs):
        raise SystemExit(f"plain_adapter: --lrs must be positive learning rates, got {args.lrs!r}")
    out, t0, b = Path(args.out), time.time(), recipe.BUDGETS[args.budget]
    data = out / "data"
    recipe.make_data(data, b, 0)  # the recipe's scenes (seed 0: the shipped model's)
    rows, val = recipe.stage1_files(data, b)  # the shipped reasoner's stage-1 rows and validation rows
    data_s = time.time() - t0

    bb = load_backbone(args.model)
    n_reasoner, source = reasoner_params(args.model, args.reasoner, bb)
    per_rank = lora_params_per_rank(bb)
    rank = max(1, round(n_reasoner / per_rank))
    alpha = args.lora_alpha or 4 * rank
    untrained = plain_val_loss(bb, val)
    t1 = time.time()
    recipe.log(f"reasoner {n_reasoner} parameters ({source}); LoRA rank {rank}: {rank * per_rank}; untrained plain "
               f"val loss {untrained:.4f}")

    base = recipe.train_config(model=args.model, data=str(rows), val_data=str(val), plain_adapter=True,
                               steps=args.short_steps, batch_size=b.batch1, warmup=0.05, seed=args.seed,
                               lora_rank=rank, lora_alpha=alpha, save_every=b.save_every, keep=1,
                               progress=sys.stderr.isatty())
    sweep = []
    for i, lr in enumerate(lrs):
        s = run(dataclasses.replace(base, lr=lr, out=str(out / "sweep" / f"lr{i}_{lr:.2e}")))
        sweep.append(dict(lr=lr, val_loss=s["val_loss"], train_loss=s["final"].get("loss"), dir=s["out"]))
        recipe.log(f"lr {lr:.2e}: val loss {s['val_loss']:.4f} after {args.short_steps} steps")
    best = min(sweep, key=lambda r: r["val_loss"])["lr"]
    t2 = time.time()
    full = run(dataclasses.replace(base, lr=best, steps=args.steps or b.steps1, out=str(out / "best")))
    if full["trainable_params"] != rank * per_rank:
        raise SystemExit(f"plain_adapter: the trainer trained {full['trainable_params']} LoRA parameters, "
                         f"not rank {rank} x {per_rank}")
    merged = plain_val_loss(load_backbone(str(out / "best" / "model")), val)  # what --model OUT/best/model scores
    report = dict(command="python " + " ".join([sys.argv[0]] + (argv if argv is not None else sys.argv[1:])),
                  settings=vars(args), reasoner=source, reasoner_params=n_reasoner, lora_rank=rank, lora_alpha=alpha,
                  lora_params=full["trainable_params"], lora_params_per_rank=per_rank, stage1_rows=str(rows),
                  val_rows=str(val), sweep=sweep, best_lr=best, val_loss=full["val_loss"], val_loss_merged=merged,
                  val_loss_plain=untrained, model=str(out / "best" / "model"), full=full,
                  walls=dict(data_s=round(data_s, 1), sweep_s=round(t2 - t1, 1), full_s=round(time.time() - t2, 1),
                             total_s=round(time.time() - t0, 1)), machine=machine_info("cpu"))
    (out / "result.json").write_text(json.dumps(report, indent=1, default=str) + "\n")
    recipe.log(f"done in {time.time() - t0:.0f} s: val loss {full['val_loss']:.4f} at lr {best:.2e} (untrained "
               f"{untrained:.4f}); the merged model: {out / 'best' / 'model'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
