"""The shipped reasoner's stage 1 again at other seeds (reasoner init, data order, dropout), on the same backbone,
rows and settings as the recipe (training/mini/train.py: its stage1 function), so the loop's result can be read
against the spread between reasoners trained the same way. Seed 0 is the recipe's own: its reasoner must equal the
shipped one (checked and written to OUT/result.json as `seed0_equals_shipped`).

    python training/mini/stage1_seeds.py --out runs/s1-seeds --seeds 0,1,2 --threads 1
    python benchmarks/bench_reasoner.py --model mini-social --reasoner runs/s1-seeds/seed1/reasoner \\
        --configs plain,trained --n 5000 --out runs/s1-test-1 --json benchmarks/results/mini_v2_seed1.json

Writes OUT/data (the recipe's data, seed 0), OUT/seedS (each run: reasoner/, summary.json) and OUT/result.json
(per-seed validation loss, walls, machine).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import train as recipe  # noqa: E402  (the mini recipe: its data, settings and stage 1)


def same_weights(a: Path, b: Path) -> bool:
    from safetensors.numpy import load_file

    x, y = load_file(str(a / "reasoner.safetensors")), load_file(str(b / "reasoner.safetensors"))
    return x.keys() == y.keys() and all((x[k] == y[k]).all() for k in x)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--model", default="mini-social", help="the backbone (a preset name or a directory)")
    ap.add_argument("--seeds", default="0,1,2", help="stage-1 seeds, comma-separated")
    ap.add_argument("--budget", default="v2", choices=sorted(recipe.BUDGETS))
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    try:
        seeds = [int(s) for s in args.seeds.split(",")]
    except ValueError:
        raise SystemExit(f"stage1_seeds: --seeds wants integers, comma-separated, not {args.seeds!r}") from None
    import torch

    from edgevr.presets import SHIPPED, shipped_dir
    from edgevr.benchlib.env import machine_info

    torch.set_num_threads(args.threads)
    out, b, t0 = Path(args.out), recipe.BUDGETS[args.budget], time.time()
    model_dir = shipped_dir(args.model) if args.model in SHIPPED else Path(args.model)
    recipe.make_data(out / "data", b, 0)  # the recipe's rows (seed 0: the shipped model's)
    runs = {}
    for s in seeds:
        t = time.time()
        summary = recipe.stage1(out / f"seed{s}", out / "data", model_dir, b, s, "image_first", b.steps1,
                                resume=True, progress=sys.stderr.isatty())
        runs[s] = {"val_loss": summary.get("val_loss"), "steps": summary.get("steps"), "wall_s": round(time.time() - t, 1)}
        recipe.log(f"stage 1 seed {s}: {json.dumps(runs[s])}")
    shipped = model_dir / "reasoner"
    report = dict(command="python " + " ".join([sys.argv[0]] + (argv if argv is not None else sys.argv[1:])),
                  model=str(args.model), budget=args.budget, runs=runs, machine=machine_info("cpu"),
                  wall_s=round(time.time() - t0, 1))
    if 0 in seeds and (shipped / "reasoner.safetensors").is_file():
        report["seed0_equals_shipped"] = same_weights(out / "seed0" / "reasoner", shipped)
    (out / "result.json").write_text(json.dumps(report, indent=1, default=str) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
