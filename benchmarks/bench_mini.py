"""The paper's tables in miniature on the shipped mini-social model: the intention MCQ on a held-out test split
(synth seed 900, never used by training/mini/train.py), with 95% intervals.

    python benchmarks/bench_mini.py --n 1000 --hard --out runs/mini-bench \
        --json benchmarks/results/mini_intentions_hard.json

  rows     `edgevr ablate` (edgevr.ablate.run_ablation) on the split: plain image/prompt first, duplicated image,
           loop image/prompt first, removing the original, no MLP (the model's reasoner-no_mlp/, trained by
           `edgevr train --no-mlp`); accuracy with its Wilson interval, and each row's difference from the plain
           model with a paired bootstrap interval
  loss     held-out pass-2 loss (edgevr.train.eval_loss) of the loop with the trained reasoner vs the untrained
           one (zero unmerger: exactly the plain model seeing its image twice) and vs the plain model
  adaptive accuracy and mean FLOPs against tau, from the plain and loop rows' records (adaptive answers from pass 1
           when its first-token probability is above tau, otherwise it is the loop: exact, since pass 1 is the
           plain model's); the smallest tau keeping >= 99% of the loop's answers, checked by a real adaptive run
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

TEST_SEED = 900
ROW_KEYS = ["plain-image_first", "plain-prompt_first", "duplicate_image", "loop-image_first", "loop-prompt_first",
            "no_original", "no_mlp"]


def recipe():
    """training/mini/train.py as a module (the answer format it teaches)."""
    import importlib.util

    if "mini_recipe" not in sys.modules:
        spec = importlib.util.spec_from_file_location("mini_recipe", Path(__file__).resolve().parents[1] / "training"
                                                      / "mini" / "train.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules["mini_recipe"] = mod
        spec.loader.exec_module(mod)
    return sys.modules["mini_recipe"]


def wilson(k: int, n: int, z: float = 1.96) -> list[float]:
    if n == 0:
        return [float("nan"), float("nan")]
    p, d = k / n, 1 + z * z / n
    c, h = (p + z * z / (2 * n)) / d, z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return [round(max(0.0, c - h), 4), round(min(1.0, c + h), 4)]


def bootstrap(d: np.ndarray, w: np.ndarray | None = None, n_boot: int = 4000, seed: int = 0) -> tuple[float, list]:
    """The w-weighted mean of per-item differences d (w: ones) and its percentile-bootstrap 95% interval, items
    resampled."""
    w = np.ones_like(d) if w is None else w
    idx = np.random.default_rng(seed).integers(0, d.size, (n_boot, d.size))
    boots = (d[idx] * w[idx]).sum(1) / w[idx].sum(1)
    return float((d * w).sum() / w.sum()), [float(np.quantile(boots, 0.025)), float(np.quantile(boots, 0.975))]


def paired_diff(a: np.ndarray, b: np.ndarray, n_boot: int = 4000, seed: int = 0) -> dict:
    """mean(b - a) over the same items, with a percentile-bootstrap 95% interval (items resampled)."""
    diff, ci = bootstrap(b.astype(float) - a.astype(float), None, n_boot, seed)
    return {"diff": round(diff, 4), "ci": [round(x, 4) for x in ci]}


def heldout_loss(bb, trained, test: Path, n: int, n_boot: int = 4000, seed: int = 0) -> dict:
    """Held-out answer loss of the first n test rows (answers as the recipe teaches them): the loop with the trained
    reasoner, the untrained loop (zero unmerger: the image twice), the plain model; trained - untrained with a
    percentile-bootstrap 95% interval (rows resampled, token-weighted like the means)."""
    from edgevr.datasets import read_train_files
    from edgevr.reasoner import VisualReasoner
    from edgevr.train import Examples, TrainConfig, row_losses

    taught = test.with_name("test_as_trained.jsonl")
    taught.write_text("".join(json.dumps(recipe().mcq_text(json.loads(x))) + "\n"
                              for x in test.read_text().splitlines()[:n]))
    ex = Examples(bb, read_train_files([taught]).records, TrainConfig(image_height=0, max_answer_tokens=96), cache=64)
    (st, nt), (su, _) = row_losses(bb, trained, ex, 8), row_losses(bb, VisualReasoner.for_backbone(bb), ex, 8)
    sp, n_p = row_losses(bb, None, ex, 8, plain=True)
    st, su, nt = np.array(st), np.array(su), np.array(nt, dtype=float)
    diff, ci = bootstrap((st - su) / nt, nt, n_boot, seed)  # per-token differences, weighted by tokens
    return {"rows": len(ex), "trained_loop": float(st.sum() / nt.sum()), "untrained_loop": float(su.sum() / nt.sum()),
            "plain": float(sum(sp) / sum(n_p)), "trained_minus_untrained": {"diff": diff, "ci": ci},
            "rows_lower_with_trained": round(float(np.mean(st < su)), 4)}


def write_split(out: Path, n: int, hard: bool, size, seed: int = TEST_SEED, people: bool = False) -> Path:
    from edgevr.synth import make_people_sample, make_sample

    test = out / "test.jsonl"
    if test.is_file() and len(test.read_text().splitlines()) == n:
        return test
    (out / "images").mkdir(parents=True, exist_ok=True)
    rows = []
    for i in range(n):
        s = make_people_sample(i, seed, size) if people else make_sample(i, seed, size, hard=hard)
        rel = f"images/{s.id}.png"
        s.image.save(out / rel, format="PNG")
        rows.append(json.dumps(s.row(rel)))
    test.write_text("".join(r + "\n" for r in rows))
    return test


def split_parser(description: str, out: str) -> argparse.ArgumentParser:
    """The flags every mini-social benchmark shares: model, the test split, decoding, threads, output."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--model", default="mini-social")
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--hard", action="store_true", help="the --hard split (default: the default split)")
    ap.add_argument("--people", action="store_true", help="the people split (the question names one of 2-3 people)")
    ap.add_argument("--seed", type=int, default=TEST_SEED,
                    help=f"the split's synth seed (default {TEST_SEED}, the test split; 300: reasoner_sweep's "
                         f"selection split, for choices made before the test)")
    ap.add_argument("--size", default="320x180")
    ap.add_argument("--max-new-tokens", type=int, default=16,
                    help="an MCQ answer is a behaviour phrase and its letter (13 tokens at most)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=out)
    ap.add_argument("--json", required=True)
    return ap


def open_split(args) -> tuple[Path, Path, tuple[int, int]]:
    """Sets torch's threads; (OUT/default|hard, the split's test.jsonl, frame size), the split written once."""
    import torch

    torch.set_num_threads(args.threads)
    w, h = (int(x) for x in args.size.split("x"))
    if args.hard and args.people:
        raise SystemExit("--hard and --people are two different splits: pick one")
    name = "people" if args.people else "hard" if args.hard else "default"
    out = Path(args.out) / (name if args.seed == TEST_SEED else f"{name}-seed{args.seed}")
    return out, write_split(out / "data", args.n, args.hard, (w, h), args.seed, args.people), (w, h)


def write_results(path: str, report: dict, md: str) -> None:
    """The benchmark's JSON at `path` and its markdown beside it (printed too)."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(report, indent=1) + "\n")
    Path(path).with_suffix(".md").write_text(md)
    print(md)


def records(run: Path) -> dict:
    rows = [json.loads(x) for x in (run / "records.jsonl").read_text().splitlines() if x.strip()]
    return {r["id"]: r for r in rows if not r.get("bad")}


def flops_per_sample(bb, reasoner, test: Path, k: int, max_new_tokens: int) -> dict:
    """Mean FLOPs of one call of baseline and loop over the first k test items (torch's FLOP counter)."""
    from edgevr.bench import count_flops
    from edgevr.datasets import load_image, read_intentions
    from edgevr.engine import EngineSpec, open_engine
    from edgevr.synth import format_mcq

    eng = open_engine(EngineSpec(reasoner=None), bb=bb, reasoner=reasoner)
    rows = read_intentions(test).records[:k]
    out = {}
    for mode in ("baseline", "loop"):
        out[mode] = float(np.mean([count_flops(eng, [load_image(r.image_path)], [format_mcq(r.question, r.options)],
                                               mode, 0.5, max_new_tokens) for r in rows]))
    return out


QUESTIONS = {  # the short questions the recipe teaches: reply -> right or wrong, from what render_scene drew
    "doing": ("What is the person on the {side} doing?", lambda s: recipe().PHRASES[s.label]),
    "shirt": ("What colour is the shirt of the person on the {side}?", lambda s: s.info["person_shirt"]),
    "lights": ("What colour are the robot's lights?", lambda s: s.info["robot_accent"]),
}


def short_questions(bb, n: int, hard: bool, size) -> dict:
    """Accuracy of the plain model on the short image questions over the first n test scenes, and the same with
    each scene's question asked of the next scene's image (a model that ignores the image scores the same)."""
    from edgevr.engine import EngineSpec, open_engine
    from edgevr.synth import make_sample

    eng = open_engine(EngineSpec(reasoner=None), bb=bb)
    scenes = [make_sample(i, TEST_SEED, size, hard=hard) for i in range(n)]
    out = {}
    for key, (q, ref) in QUESTIONS.items():
        own = other = 0
        for i, s in enumerate(scenes):
            prompt = q.format(side=s.side)
            want = ref(s).lower()
            own += eng.answer(s.image, prompt, mode="baseline", max_new_tokens=12).answer.lower().startswith(want)
            other += eng.answer(scenes[(i + 1) % n].image, prompt, mode="baseline",
                                max_new_tokens=12).answer.lower().startswith(want)
        out[key] = {"n": n, "accuracy": round(own / n, 4), "ci": wilson(own, n),
                    "accuracy_next_scenes_image": round(other / n, 4)}
    return out


def main(argv=None) -> int:
    ap = split_parser(__doc__.splitlines()[0], "runs/mini-bench")
    ap.add_argument("--rows", default=",".join(ROW_KEYS))
    ap.add_argument("--loss-rows", type=int, default=1000, help="test rows for the held-out loss (0 = skip)")
    ap.add_argument("--questions", type=int, default=300, help="test scenes for the short image questions (0 = skip)")
    args = ap.parse_args(argv)
    from edgevr.ablate import pick_rows, run_ablation
    from edgevr.backbones import load_backbone
    from edgevr.benchlib.env import machine_info
    from edgevr.eval import EvalConfig, run_eval, torch_engine
    from edgevr.reasoner import resolve_reasoner

    t0 = time.time()
    out, test, (w, h) = open_split(args)
    cfg = EvalConfig(task="intentions", model=args.model, data=str(test), max_new_tokens=args.max_new_tokens,
                     out=str(out / "ablate"))
    _, table = run_ablation(cfg, pick_rows(args.rows), resume=True, progress=sys.stderr.isatty())
    recs = {t["row"]: records(out / "ablate" / t["row"]) for t in table}
    ids = sorted(set.intersection(*(set(r) for r in recs.values())))
    correct = {k: np.array([recs[k][i]["correct"] for i in ids]) for k in recs}
    base = correct["plain-image_first"]
    rows = []
    for t in table:
        c = correct[t["row"]]
        rows.append({"row": t["row"], "name": t["name"], "mode": t["mode"], "order": t["order"],
                     "ablation": t["ablation"], "n": int(c.size), "accuracy": round(float(c.mean()), 4),
                     "ci": wilson(int(c.sum()), int(c.size)), "unparsed": t["summary"]["unparsed"],
                     "vs_plain": paired_diff(base, c) if t["row"] != "plain-image_first" else None,
                     "mean_latency_ms": round(t["summary"]["mean_latency_ms"], 1)})
    report = {"model": args.model, "split": {"hard": args.hard, "synth_seed": TEST_SEED, "n": args.n,
                                             "size": [w, h], "file": str(test)},
              "max_new_tokens": args.max_new_tokens, "rows": rows}

    bb = load_backbone(args.model)
    trained = resolve_reasoner("auto", bb, order="image_first")
    if args.questions:
        report["short_questions"] = short_questions(bb, args.questions, args.hard, (w, h))
    if args.loss_rows:
        report["heldout_pass2_loss"] = heldout_loss(bb, trained, test, args.loss_rows)

    if {"plain-image_first", "loop-image_first"} <= set(recs):
        fl = flops_per_sample(bb, trained, test, 8, args.max_new_tokens)
        p = np.array([recs["plain-image_first"][i]["first_token_prob"] for i in ids])
        loop = correct["loop-image_first"]
        parsed_b = [recs["plain-image_first"][i]["parsed"] for i in ids]
        parsed_l = [recs["loop-image_first"][i]["parsed"] for i in ids]
        sweep = []
        for tau in sorted({0.0, 1.0, *np.round(np.quantile(p, np.linspace(0.05, 0.95, 19)), 4).tolist()}):
            skip = p > tau
            acc = np.where(skip, base, loop)
            same = np.mean([(pb if s else pl) == pl for pb, pl, s in zip(parsed_b, parsed_l, skip)])
            sweep.append({"tau": tau, "accuracy": round(float(acc.mean()), 4), "ci": wilson(int(acc.sum()), acc.size),
                          "pass2_fraction": round(float(1 - skip.mean()), 4),
                          "agreement_with_loop": round(float(same), 4),
                          "mean_tflops": (fl["baseline"] + (1 - skip.mean()) * (fl["loop"] - fl["baseline"])) / 1e12})
        keep = [s for s in sweep if s["agreement_with_loop"] >= 0.99]
        pick = min(keep, key=lambda s: s["tau"]) if keep else None
        check = None
        if pick is not None and pick["tau"] < 1.0:
            rc = replace(cfg, mode="adaptive", tau=pick["tau"], out=str(out / f"adaptive-{pick['tau']}"))
            s = run_eval(rc, resume=True, engine=torch_engine(rc, bb), progress=sys.stderr.isatty())
            check = {"tau": pick["tau"], "accuracy": round(s["accuracy"], 4), "pass2_skipped": s["pass2_skipped"],
                     "predicted_accuracy": pick["accuracy"], "predicted_pass2_fraction": pick["pass2_fraction"]}
        report["adaptive"] = {"tflops_per_sample": {k: v / 1e12 for k, v in fl.items()},
                              "loop_over_baseline_flops": fl["loop"] / fl["baseline"], "sweep": sweep,
                              "tau_keeping_99pct_of_loop": pick, "real_run_at_that_tau": check}
    report["machine"] = machine_info("cpu")
    report["wall_s"] = round(time.time() - t0, 1)
    write_results(args.json, report, markdown(report))
    return 0


def markdown(r: dict) -> str:
    sp = r["split"]
    lines = [f"# mini-social on the {'hard' if sp['hard'] else 'default'} intention split "
             f"(synth seed {sp['synth_seed']}, n={sp['n']}, {sp['size'][0]}x{sp['size'][1]})", "",
             f"| row | accuracy [95% CI] | vs plain, paired [95% CI] | unparsed | mean latency ms "
             f"({r['machine']['torch_threads']} threads) |",
             "|---|---|---|---|---|"]
    for x in r["rows"]:
        vs = "-" if x["vs_plain"] is None else f"{x['vs_plain']['diff']:+.3f} [{x['vs_plain']['ci'][0]:+.3f}, " \
                                               f"{x['vs_plain']['ci'][1]:+.3f}]"
        lines.append(f"| {x['name']} | {x['accuracy']:.3f} [{x['ci'][0]:.3f}, {x['ci'][1]:.3f}] | {vs} | "
                     f"{x['unparsed']} | {x['mean_latency_ms']} |")
    if "short_questions" in r:
        lines += ["", "| short question (plain model) | accuracy [95% CI] | asked of the next scene's image |",
                  "|---|---|---|"]
        for k, q in r["short_questions"].items():
            lines.append(f"| {QUESTIONS[k][0].format(side='SIDE')} | {q['accuracy']:.3f} [{q['ci'][0]:.3f}, "
                         f"{q['ci'][1]:.3f}] | {q['accuracy_next_scenes_image']:.3f} |")
    if "heldout_pass2_loss" in r:
        lo = r["heldout_pass2_loss"]
        d = lo["trained_minus_untrained"]
        lines += ["", f"Held-out answer loss ({lo['rows']} rows): trained loop {lo['trained_loop']:.4f}, untrained "
                      f"loop {lo['untrained_loop']:.4f} (trained - untrained {d['diff']:+.4f} [{d['ci'][0]:+.4f}, "
                      f"{d['ci'][1]:+.4f}]; lower on {lo['rows_lower_with_trained']:.1%} of rows), plain model "
                      f"{lo['plain']:.4f}."]
    if "adaptive" in r:
        a = r["adaptive"]
        lines += ["", f"Adaptive: loop/baseline FLOPs {a['loop_over_baseline_flops']:.2f}x "
                      f"({a['tflops_per_sample']['baseline'] * 1e3:.2f} / {a['tflops_per_sample']['loop'] * 1e3:.2f} "
                      f"GFLOPs per sample).", "",
                  "| tau | accuracy [95% CI] | pass 2 run | agreement with loop | FLOPs x baseline |",
                  "|---|---|---|---|---|"]
        fb = a["tflops_per_sample"]["baseline"]
        for s in a["sweep"]:
            lines.append(f"| {s['tau']:.4f} | {s['accuracy']:.3f} [{s['ci'][0]:.3f}, {s['ci'][1]:.3f}] | "
                         f"{s['pass2_fraction']:.3f} | {s['agreement_with_loop']:.3f} | {s['mean_tflops'] / fb:.2f} |")
        pick, chk = a["tau_keeping_99pct_of_loop"], a["real_run_at_that_tau"]
        if pick:
            lines += ["", f"Smallest tau keeping >= 99% of the loop's answers: {pick['tau']:.4f} "
                          f"({pick['mean_tflops'] / fb:.2f}x baseline FLOPs, accuracy {pick['accuracy']:.3f})."]
        if chk:
            lines.append(f"A real adaptive run at that tau: accuracy {chk['accuracy']:.3f} (predicted "
                         f"{chk['predicted_accuracy']:.3f}), pass 2 skipped on {chk['pass2_skipped']} items.")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
