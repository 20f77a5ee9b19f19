"""Train the loop on the synthetic social-scene set and compare, on the held-out test split:

  baseline        the plain model (pass 1 only): CE of the answer given the prompt and the image
  loop untrained  the two-pass loop with the untrained reasoner (zero unmerger: no hint)
  loop trained    the two-pass loop with the reasoner this script trains (edgevr.train)

Metrics: answer-token cross-entropy; MCQ accuracy by likelihood (the option "X) caption" with the lowest
mean token loss under the same two_pass_loss); MCQ accuracy of greedy answers (Engine.answer +
answers.parse_choice). With a tiny *random* preset the frozen LLM is untrained, so the numbers measure
whether the trainer moves the loop, not the paper's accuracy.

  python benchmarks/bench_train.py --json runs/bench_train.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

import torch  # noqa: E402

from edgevr.backbones import load_backbone  # noqa: E402
from edgevr.cliargs import parse_size  # noqa: E402
from edgevr.datasets import read_intentions, read_train  # noqa: E402
from edgevr.loop import two_pass_loss  # noqa: E402
from edgevr.reasoner import resolve_reasoner  # noqa: E402
from edgevr.synth import write_dataset  # noqa: E402
from edgevr.train import Examples, TrainConfig, eval_loss, mcq_accuracy, train  # noqa: E402


@torch.no_grad()
def likelihood_accuracy(bb, reasoner, ex: Examples, rows, plain: bool) -> float:
    """Pick the option whose answer text has the lowest mean token loss; fraction right."""
    eos = bb.tokenizer.eos_token_id
    hits = 0
    for i, r in enumerate(rows):
        scores = []
        for k, opt in enumerate(r.options):
            ans = bb.encode_text(f"{chr(65 + k)}) {opt}") + [eos]
            images, plans, answers = ex.batch([i], plain=plain, answers=[ans])
            loss, st = two_pass_loss(bb, reasoner, images, plans, answers, reduction="sum")
            scores.append(float(loss) / st["n_tokens"])
        hits += min(range(len(scores)), key=scores.__getitem__) == r.answer
    return hits / max(len(rows), 1)


def evaluate(name: str, bb, reasoner, ex, rows, test_path, args, plain=False) -> dict:
    t = time.time()
    if reasoner is not None:
        reasoner.eval()
    out = dict(system=name, loss=eval_loss(bb, reasoner, ex, args.batch_size, plain=plain),
               mcq_acc_likelihood=likelihood_accuracy(bb, reasoner, ex, rows, plain))
    out["mcq_acc_greedy"] = mcq_accuracy(bb, reasoner, test_path, len(rows), args.image_height,
                                         mode="baseline" if plain else "loop")
    out["eval_s"] = round(time.time() - t, 1)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="tiny-qwen2.5-vl")
    p.add_argument("--out", default="runs/bench_train")
    p.add_argument("--n", type=int, default=250, help="synthetic images (80/10/10 split)")
    p.add_argument("--size", default="640x360", help="synthetic frame size (the paper's 360p)")
    p.add_argument("--image-height", type=int, default=360)
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--lr", type=float, default=3e-3)
    p.add_argument("--stage", type=int, default=1)
    p.add_argument("--eval-n", type=int, default=25, help="test rows scored")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, help="write the results here")
    args = p.parse_args(argv)

    out = Path(args.out)
    data = out / "data"
    if not (data / "test.jsonl").is_file():
        write_dataset(data, args.n, args.seed, size=parse_size(args.size))
    t0 = time.time()
    cfg = TrainConfig(model=args.model, data=str(data / "train.jsonl"), val_data=str(data / "val.jsonl"),
                      out=str(out / "train"), stage=args.stage, lr=args.lr, steps=args.steps,
                      batch_size=args.batch_size, image_height=args.image_height, seed=args.seed, warmup=0.1)
    summary = train(cfg)
    train_s = time.time() - t0

    test = str(data / "test.jsonl")
    rows = read_intentions(test).records[:args.eval_n]
    results = []
    for name, spec, plain in [("baseline", None, True), ("loop untrained", "init", False),
                              ("loop trained", str(out / "train" / "reasoner"), False)]:
        bb = load_backbone(args.model)  # fresh: a trained stage-2 adapter must not leak into the others
        reasoner = resolve_reasoner(spec, bb)
        ex = Examples(bb, read_train(test).records[:args.eval_n], cfg)
        results.append(evaluate(name, bb, reasoner, ex, rows, test, args, plain=plain))

    report = dict(command=" ".join([sys.executable] + sys.argv), machine=dict(
        platform=platform.platform(), processor=platform.processor() or platform.machine(), cpus=os.cpu_count(),
        torch=torch.__version__, threads=torch.get_num_threads(), cuda=torch.cuda.is_available()),
        config=vars(args), train=dict(seconds=round(train_s, 1), steps=args.steps,
                                      final_train_loss=summary["final"]["loss"], val_loss=summary.get("val_loss")),
        test_rows=len(rows), chance=0.25, results=results)
    print("| system | test loss | MCQ acc (likelihood) | MCQ acc (greedy) |")
    print("|---|---|---|---|")
    for r in results:
        print(f"| {r['system']} | {r['loss']:.4f} | {r['mcq_acc_likelihood']:.3f} | {r['mcq_acc_greedy']:.3f} |")
    print(f"\n{args.model}, stage {args.stage}, {args.steps} steps x batch {args.batch_size}, lr {args.lr}, "
          f"trained in {train_s:.0f} s; {len(rows)} test rows (chance 0.25)")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
