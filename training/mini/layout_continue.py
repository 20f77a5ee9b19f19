"""Issue 27's layout question, asked cheaply: does more training in the paper's pass-2 layout make the shipped
backbone read two images as well as one? Continues the shipped mini-social backbone (its LLM and merger; the
vision tower's patch embedding and blocks stay frozen, as in the recipe's stage 0) on the recipe's own training
rows with `--share` of the image rows in the pass-2 layout: half the image twice (duplicate_plan), half a second
span re-encoded with a random hint of 0-1x the patch norm (RandomHint); 3 of 4 rows image first. Then measure it
with benchmarks/bench_reasoner.py --gate on the selection split (synth seed 300):

    python training/mini/layout_continue.py --out runs/layout --steps 400 [--data A_RECIPE_RUN/data]
    python benchmarks/bench_reasoner.py --model runs/layout/model --configs plain,duplicate --seed 300 \\
        --n 1000 --control-n 1000 --gate --json benchmarks/results/mini_layout_gate.json

The recipe's v2 budget trains this from scratch in every phase (~2 h of a quiet 2-core CPU); this continuation is
the answer that fits one sitting, and says nothing about what training from scratch would give.
"""

from __future__ import annotations

import argparse
import json
import math
import random
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import train as recipe  # noqa: E402  (the mini recipe: its rows, plans and RandomHint)


def continued_backbone(model: str):
    """(backbone, its trained parameters): the recipe's stage 0 continued — LLM and merger, the tower's blocks frozen."""
    from edgevr.backbones.load import load_backbone

    bb = load_backbone(model)
    bb.model.float().train()
    for name, p in bb.model.named_parameters():
        p.requires_grad_(not name.startswith("model.visual.") or name.startswith("model.visual.merger."))
    return bb, [p for p in bb.model.parameters() if p.requires_grad]


def optimizer(params, lr: float, steps: int):
    """AdamW with 5 % linear warm-up, then cosine to 0 over `steps`."""
    import torch

    opt = torch.optim.AdamW(params, lr=lr, betas=(0.9, 0.95), weight_decay=0.01)
    warm = max(1, steps // 20)
    return opt, torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min(1.0, (s + 1) / warm) * 0.5 * (
        1 + math.cos(math.pi * min(1.0, s / max(1, steps)))))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="mini-social")
    ap.add_argument("--data", default=None, help="a recipe run's data directory (mcqtext_train.jsonl, "
                    "text_train.jsonl); default: OUT/data, rendered here as the recipe's full budget renders it")
    ap.add_argument("--out", required=True)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--lr", type=float, default=2e-4)
    ap.add_argument("--share", type=float, default=0.4, help="image rows in the pass-2 layout")
    ap.add_argument("--people", action="store_true", help="keep the people split's rows (default: the old scenes)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    import torch

    from edgevr.datasets import read_train_files
    from edgevr.files import write_json
    from edgevr.loop import two_pass_loss
    from edgevr.train import Examples

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    t0, out = time.time(), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    data = Path(args.data) if args.data else out / "data"
    if not args.data:
        recipe.make_data(data, recipe.BUDGETS["full"], 0)  # the shipped model's own scenes (seed 0; done once)
    bb, params = continued_backbone(args.model)
    records = read_train_files([data / "mcqtext_train.jsonl", data / "text_train.jsonl"]).records
    n_mcq = len((data / "mcqtext_train.jsonl").read_text().splitlines())  # the MCQ rows come first
    keep = [i for i, r in enumerate(records) if args.people or not any(Path(x).name.startswith("p") for x in r.image_paths)]
    pools = [[i for i in keep if i < n_mcq], [i for i in keep if i >= n_mcq]]  # half MCQ, half free text (L3's mix)
    exs = {o: Examples(bb, records, recipe.train_config(order=o), cache=64) for o in ("image_first", "prompt_first")}
    opt, sched = optimizer(params, args.lr, args.steps)
    norm, log = {}, []
    for step in range(args.steps):
        rng = random.Random(f"edgevr-layout:{args.seed}:{step}")
        parts: dict = {}
        for _ in range(args.batch):
            i = rng.choice(pools[rng.random() < 0.5])
            kind = "plain" if rng.random() >= args.share else ("hint" if rng.random() < 0.5 else "dup")
            order = "prompt_first" if rng.random() < 0.25 else "image_first"
            parts.setdefault((order, kind), []).append(i)
        tokens = sum(exs["image_first"].n_tokens(i) for idx in parts.values() for i in idx)
        total = 0.0
        for (order, kind), idx in parts.items():
            images, plans, answers, hint = recipe.layout_rows(bb, exs[order], idx, kind, args.seed * 100003 + step,
                                                              norm)
            loss, _ = two_pass_loss(bb, hint, images, plans, answers, reduction="sum", train_encoder=True)
            (loss / tokens).backward()
            total += float(loss.detach())
        grad = float(torch.nn.utils.clip_grad_norm_(params, 1.0))
        opt.step()
        sched.step()
        opt.zero_grad(set_to_none=True)
        row = dict(step=step + 1, loss=total / tokens, grad_norm=grad, lr=sched.get_last_lr()[0],
                   pass2_rows=sum(len(v) for (_, k), v in parts.items() if k != "plain"),
                   time_s=round(time.time() - t0, 1))
        log.append(row)
        if (step + 1) % max(1, args.steps // 10) == 0:
            recipe.log(f"layout: step {step + 1}/{args.steps} loss {row['loss']:.4f} ({row['time_s']:.0f} s)")
    bb.model.eval()
    recipe.save_checkpoint_dir(bb, out / "model")
    (out / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in log))
    write_json(out / "summary.json", dict(from_model=args.model, data=str(data), steps=args.steps, batch=args.batch,
                                          lr=args.lr, share=args.share, people=args.people, seed=args.seed,
                                          mcq_rows=len(pools[0]), text_rows=len(pools[1]), wall_s=round(time.time() - t0, 1),
                                          command="python " + " ".join(sys.argv)))
    recipe.log(f"layout: saved {out / 'model'} in {time.time() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
