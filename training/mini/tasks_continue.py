"""Issue 27 item 7, the paper's other two tasks in miniature: continues the shipped mini-social backbone (its LLM
and merger; the vision tower's patch embedding and blocks stay frozen, as in layout_continue.py) on a mix of
navigation rows (navsim expert rollouts), sequence rows (synth_seq grids and their reference descriptions; both
from training/mini/tasks.py, in the evals' own prompts and images) and the recipe's own intention rows (its MCQ and
free-text rows, half and half, to keep intention accuracy); `--share` of all rows in the loop's pass-2 layout (half
the image twice, half a second span re-encoded with a random hint, as the recipe's v2 budget), 3 of 4 image first.
Then measure it with benchmarks/bench_mini_tasks.py:

    python training/mini/tasks_continue.py --out runs/tasks [--data A_RECIPE_RUN/data]
    python benchmarks/bench_mini_tasks.py --model runs/tasks/model --reasoner edgevr/models/mini-social/reasoner \\
        --max-steps 30 --out runs/tasks-bench --json benchmarks/results/mini_tasks_continued.json

(the loop rows with the shipped reasoner, trained on the backbone before this continuation). Wall on 1 thread of
the 2-core box beside two other jobs: the rows ~2.5 min (once per OUT), ~1.3 s a step.

Writes OUT/model (an fp16 checkpoint directory), OUT/metrics.jsonl (per step) and OUT/result.json (settings, rows,
the plain model's validation loss per task before and after, walls, machine). Deterministic from --seed (the task
rows' seeds, the row draws, the random hints; the intention rows are the shipped model's own, recipe seed 0).
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import tasks  # noqa: E402  (the navigation and sequence rows)
from layout_continue import continued_backbone, optimizer  # noqa: E402  (the continuation's backbone and schedule)
import train as recipe  # noqa: E402  (the mini recipe: its rows, layouts and RandomHint)

POOLS = ("nav", "seq", "mcq", "text")


@dataclass
class Settings:
    model: str = "mini-social"
    out: str = ""
    data: str | None = None  # a recipe run's data directory; default OUT/data, rendered as the v2 budget renders it
    steps: int = 1000
    batch: int = 16
    lr: float = 2e-4
    nav: float = 0.35  # shares of the rows a step draws; the rest are intention rows, half MCQ, half free text
    seq: float = 0.25
    share: float = 0.4  # rows in the loop's pass-2 layout
    episodes: int = 400  # navigation training episodes (expert rollouts, ~20 rows each)
    sequences: int = 1000
    val: int = 48  # validation episodes and sequences; validation rows per task
    seed: int = 0
    threads: int = 1


def parse(argv) -> Settings:
    d = Settings()
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True)
    for k in ("model", "data", "steps", "batch", "lr", "nav", "seq", "share", "episodes", "sequences", "val",
              "seed", "threads"):
        v = getattr(d, k)
        ap.add_argument(f"--{k}", type=type(v) if v is not None else str, default=v)
    s = Settings(**vars(ap.parse_args(argv)))
    if not (0 <= s.nav and 0 <= s.seq and s.nav + s.seq <= 1 and 0 <= s.share <= 1):
        raise SystemExit("tasks_continue.py: error: --nav, --seq >= 0 with --nav + --seq <= 1; --share in [0, 1]")
    if not 0 <= s.seed < 100:
        raise SystemExit("tasks_continue.py: error: --seed must be in 0-99")
    return s


def draw(rng: random.Random, s: Settings) -> str:
    u = rng.random()
    if u < s.nav:
        return "nav"
    if u < s.nav + s.seq:
        return "seq"
    return "mcq" if rng.random() < 0.5 else "text"


def spread(records: list, n: int) -> list:
    """n of the records, evenly spaced (validation rows from every episode, not the first few episodes' steps)."""
    return records[::max(1, len(records) // n)][:n]


def val_losses(bb, sets: dict) -> dict:
    from edgevr.train import eval_loss

    return {k: round(eval_loss(bb, None, ex, batch_size=8, plain=True), 4) for k, ex in sets.items()}


def main(argv=None) -> int:
    s = parse(argv)
    import torch

    from edgevr.backbones import save_backbone
    from edgevr.benchlib.env import machine_info
    from edgevr.datasets import read_train_files
    from edgevr.files import write_json
    from edgevr.loop import two_pass_loss
    from edgevr.train import Examples

    torch.set_num_threads(s.threads)
    torch.manual_seed(s.seed)
    t0, out = time.time(), Path(s.out)
    out.mkdir(parents=True, exist_ok=True)
    data = Path(s.data) if s.data else out / "data"
    if not s.data:
        recipe.make_data(data, recipe.BUDGETS["v2"], 0)  # the shipped model's own scenes (seed 0; done once)
    task_data = out / "task-data"
    sizes = tasks.make_task_data(task_data, s.episodes, s.sequences, s.val, s.seed)
    walls = {"data_s": round(time.time() - t0, 1)}
    recipe.log(f"tasks: {json.dumps({k: v['rows'] for k, v in sizes.items()})}")

    files = {"nav": task_data / "nav_train.jsonl", "seq": task_data / "seq_train.jsonl",
             "mcq": data / "mcqtext_train.jsonl", "text": data / "text_train.jsonl"}
    records, pools = [], {}
    for k in POOLS:
        got = read_train_files([files[k]]).records
        pools[k] = list(range(len(records), len(records) + len(got)))
        records += got

    bb, params = continued_backbone(s.model)
    exs = {o: Examples(bb, records, recipe.train_config(order=o), cache=256) for o in ("image_first", "prompt_first")}
    val_files = {"navigation": task_data / "nav_val.jsonl", "sequences": task_data / "seq_val.jsonl",
                 "intentions": data / "mcqtext_val.jsonl"}
    vals = {k: Examples(bb, spread(read_train_files([f]).records, s.val), recipe.train_config(), cache=s.val)
            for k, f in val_files.items()}
    t = time.time()
    before = val_losses(bb, vals)
    walls["val_before_s"] = round(time.time() - t, 1)
    recipe.log(f"tasks: validation loss before {before}")

    opt, sched = optimizer(params, s.lr, s.steps)
    norm, log, t = {}, [], time.time()
    for step in range(s.steps):
        rng = random.Random(f"edgevr-tasks:{s.seed}:{step}")
        parts: dict = {}
        drawn = dict.fromkeys(POOLS, 0)
        for _ in range(s.batch):
            pool = draw(rng, s)
            drawn[pool] += 1
            i = rng.choice(pools[pool])
            kind = "plain" if rng.random() >= s.share else ("hint" if rng.random() < 0.5 else "dup")
            order = "prompt_first" if rng.random() < 0.25 else "image_first"
            parts.setdefault((order, kind), []).append(i)
        tokens = sum(exs["image_first"].n_tokens(i) for idx in parts.values() for i in idx)
        total = 0.0
        for (order, kind), idx in parts.items():
            images, plans, answers, hint = recipe.layout_rows(bb, exs[order], idx, kind, s.seed * 100003 + step, norm)
            loss, _ = two_pass_loss(bb, hint, images, plans, answers, reduction="sum", train_encoder=True)
            (loss / tokens).backward()
            total += float(loss.detach())
        grad = float(torch.nn.utils.clip_grad_norm_(params, 1.0))
        opt.step()
        sched.step()
        opt.zero_grad(set_to_none=True)
        row = dict(step=step + 1, loss=total / tokens, grad_norm=grad, lr=sched.get_last_lr()[0], **drawn,
                   pass2_rows=sum(len(v) for (_, k), v in parts.items() if k != "plain"),
                   time_s=round(time.time() - t, 1))
        log.append(row)
        if (step + 1) % max(1, s.steps // 10) == 0:
            recipe.log(f"tasks: step {step + 1}/{s.steps} loss {row['loss']:.4f} ({row['time_s']:.0f} s)")
    walls["train_s"] = round(time.time() - t, 1)
    bb.model.eval()
    t = time.time()
    after = val_losses(bb, vals)
    walls["val_after_s"] = round(time.time() - t, 1)
    recipe.log(f"tasks: validation loss after {after}")
    save_backbone(bb, out / "model", dtype="fp16")
    (out / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in log))
    walls["total_s"] = round(time.time() - t0, 1)
    write_json(out / "result.json", dict(
        command="python training/mini/tasks_continue.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        settings=asdict(s), data=str(data), task_data=sizes,
        rows={k: len(v) for k, v in pools.items()}, val_rows={k: len(v) for k, v in vals.items()},
        val_loss_plain={"before": before, "after": after}, walls=walls,
        machine=machine_info("cpu") | {"threads": s.threads}))
    recipe.log(f"tasks: saved {out / 'model'} in {walls['total_s']:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
