"""Stage 1 redone the way the paper does it, on the shipped mini-social backbone: a learning-rate sweep of short
runs (log-spaced, bounded hint), each scored by greedy MCQ accuracy on a selection split of its own seed (never
the test seed, never training scenes), then the best learning rate trained for the full steps. Everything runs on
the package's trainer (edgevr.train: its checkpoints, guards, metrics and sweep).

    python training/mini/reasoner_sweep.py --out runs/reasoner-sweep [--order image_first] [--threads 2]
    python training/mini/reasoner_sweep.py --out runs/rs-people --model runs/v2/mini-social --budget v2 --people \
        --order prompt_first            # the people split, where the question can steer a prompt-first hint

Writes OUT/sweep (edgevr sweep's runs, sweep.json/md, loss curves), OUT/best (the full run: reasoner/, summary)
and OUT/result.json (settings, per-lr scores, the chosen lr, walls, machine).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import train as recipe  # noqa: E402  (the mini recipe: its data and settings)

SELECT_SEED = 300  # the selection split: its own scenes (training 100+, validation 200+, test 900)


def selection_split(out: Path, n: int, size, people: bool = False) -> Path:
    """n scenes at SELECT_SEED as intentions rows: the default split (the population of the test split), or with
    `people` the people split (the question names one of 2-3 people: where language can steer)."""
    from edgevr.synth import make_people_sample, make_sample

    path = out / ("mcq_select_people.jsonl" if people else "mcq_select.jsonl")
    if path.is_file() and len(path.read_text().splitlines()) == n:
        return path
    (out / "images").mkdir(parents=True, exist_ok=True)
    rows = []
    for i in range(n):
        s = make_people_sample(i, SELECT_SEED, size) if people else make_sample(i, SELECT_SEED, size)
        rel = f"images/{s.id}.png"
        s.image.save(out / rel, format="PNG")
        rows.append(json.dumps(s.row(rel)))
    path.write_text("".join(r + "\n" for r in rows))
    return path


def people_stage1_files(data: Path, b) -> tuple[Path, Path]:
    """The people-split MCQ rows of the recipe's data (written after the default and hard scenes' rows)."""
    files = []
    for name, n in (("train", b.people), ("val", b.people * b.val_scenes // max(b.scenes, 1))):
        mcq, text = ((data / f"{k}_{name}.jsonl").read_text().splitlines() for k in ("mcq", "mcqtext"))
        rows = [t for m, t in zip(mcq, text, strict=True) if "asked" in json.loads(m)]  # one text row per MCQ row
        if len(rows) != n:
            raise SystemExit(f"reasoner_sweep: {data} has {len(rows)} people rows in mcqtext_{name}.jsonl, not {n}")
        f = data / f"mcqtext_{name}_people.jsonl"
        f.write_text("".join(r + "\n" for r in rows))
        files.append(f)
    return files[0], files[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--model", default="mini-social")
    ap.add_argument("--order", default="image_first", choices=("image_first", "prompt_first"))
    ap.add_argument("--n-lrs", type=int, default=5)
    ap.add_argument("--lr-min", type=float, default=1e-4)
    ap.add_argument("--lr-max", type=float, default=3e-3)
    ap.add_argument("--short-steps", type=int, default=150, help="steps of each sweep run")
    ap.add_argument("--steps", type=int, default=500, help="steps of the best learning rate's full run")
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--hint-max", type=float, default=1.0, help="the bounded hint: hint/patch norm ratio bound")
    ap.add_argument("--select", type=int, default=1000, help="selection rows (MCQ accuracy of each run)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--budget", default="v2", choices=sorted(recipe.BUDGETS),
                    help="the recipe budget whose training data the reasoner sees (v2 adds the people split)")
    ap.add_argument("--people", action="store_true", help="train, validate and select on the people split only "
                    "(the question names one of 2-3 people; needs a budget with people scenes)")
    args = ap.parse_args(argv)
    import torch

    from edgevr.benchlib.env import machine_info
    from edgevr.train import TrainConfig, train
    from edgevr.train.config import SweepConfig
    from edgevr.train.sweep import sweep

    torch.set_num_threads(args.threads)
    out, t0 = Path(args.out), time.time()
    b = recipe.BUDGETS[args.budget]
    if args.people and not b.people:
        raise SystemExit(f"reasoner_sweep: --people needs a budget with people scenes (v2), not {args.budget!r}")
    data = out / "data"
    recipe.make_data(data, b, 0)  # the recipe's own training and validation scenes (seed 0: the shipped model's)
    rows, val = people_stage1_files(data, b) if args.people else recipe.stage1_files(data, b)
    select = selection_split(data, args.select, b.size, people=args.people)
    recipe.log(f"data ready in {time.time() - t0:.0f} s: {rows.name}, {val.name}, {select.name} ({args.select} rows)")
    base = TrainConfig(model=args.model, data=str(rows), val_data=str(val), mcq_data=str(select),
                       mcq_eval=args.select, mcq_tokens=recipe.MCQ_TOKENS, out=str(out / "sweep"), stage=1,
                       steps=args.short_steps, batch_size=args.batch_size, warmup=0.05, order=args.order,
                       seed=args.seed, hint_max=args.hint_max, image_height=0, max_answer_tokens=96,
                       save_every=50, keep=1, progress=sys.stderr.isatty())
    s = SweepConfig(n_lrs=args.n_lrs, lr_min=args.lr_min, lr_max=args.lr_max, top=2, score="mcq")
    t1 = time.time()
    res = sweep(base, s)
    sweep_s = time.time() - t1
    best_lr = res["best"][0]
    recipe.log(f"sweep done in {sweep_s:.0f} s: best lr {best_lr:.2e}; the full run ({args.steps} steps) starts")
    full = TrainConfig(**{**asdict(base), "out": str(out / "best"), "lr": best_lr, "steps": args.steps,
                          "save_every": 100, "resume": (out / "best" / "checkpoints").is_dir()})
    t2 = time.time()
    summary = train(full)
    report = dict(command="python " + " ".join([sys.argv[0]] + (argv or sys.argv[1:])), settings=vars(args),
                  sweep=res, best_lr=best_lr, full=summary, walls=dict(sweep_s=round(sweep_s, 1),
                                                                       full_s=round(time.time() - t2, 1),
                                                                       total_s=round(time.time() - t0, 1)),
                  machine=machine_info("cpu"))
    (out / "result.json").write_text(json.dumps(report, indent=1, default=str) + "\n")
    recipe.log(f"done in {time.time() - t0:.0f} s: selection accuracy {summary.get('val_mcq_acc')} at lr {best_lr:.2e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
