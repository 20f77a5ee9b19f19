"""A reasoner against the plain model and its controls on the held-out intention split of bench_mini (synth seed
900, never used by training or selection), in the paper's pass-2 layout: the plain model, the duplicated image
(the loop's layout with no hint), the shipped reasoner, the reasoner under test (--reasoner DIR), its self-hint
control (the same reasoner fed the image's own encoding: no language feedback) and, on the people split, its
mismatched-question control (pass 1 asks about another person of the scene; pass 2 the real question), and the
plain+adapter control (--plain-adapter DIR: the plain model after LoRA training of the reasoner's parameter count on
the reasoner's rows, merged). Per item:
accuracy, phrase accuracy (the answer's behaviour phrase names the right behaviour: what the hint can change) and
the letter step (wrong letter given the right phrase: what the layout can break). Paired differences with
percentile-bootstrap intervals (items resampled). Resumable: every configuration is an `edgevr eval` run with its
records on disk; --configs runs a subset, so two processes can share the work.

    python benchmarks/bench_reasoner.py --reasoner runs/reasoner-sweep/best/reasoner --n 5000 \\
        --json benchmarks/results/mini_reasoner_sweep.json [--configs plain,duplicate] [--report-only]
    python benchmarks/bench_reasoner.py --model runs/v2/stage0/model --configs plain,duplicate --seed 300 \\
        --n 1000 --control-n 1000 --gate --json ...        # issue 27's layout gate, on the selection split
"""

from __future__ import annotations

import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_mini import open_split, paired_diff, records, recipe, split_parser, wilson, write_results  # noqa: E402

CONFIGS = ("plain", "duplicate", "shipped", "trained", "self_hint", "mismatched", "plain_adapter")


def phrase_of(raw: str) -> str | None:
    """The behaviour whose recipe phrase opens the answer (None: no known phrase)."""
    text = raw.strip().lower()
    return next((b for b, p in recipe().PHRASES.items() if text.startswith(p.lower())), None)


def main(argv=None) -> int:
    ap = split_parser(__doc__.splitlines()[0], "runs/mini-reasoner")
    ap.add_argument("--reasoner", default=None, help="the reasoner under test (a directory; the trained config)")
    ap.add_argument("--plain-adapter", default=None, help="the plain+adapter control's merged model (a directory: "
                    "training/mini/plain_adapter.py's OUT/best/model)")
    ap.add_argument("--gate", action="store_true",
                    help="issue 27's layout gate on the records: duplicate within 1 point of plain and its letter "
                         "error within plain's + 1 point (exit 1 when it fails)")
    ap.add_argument("--configs", default=",".join(CONFIGS), help="the configurations this process runs")
    ap.add_argument("--control-n", type=int, default=2000, help="items of the duplicate and shipped controls (the "
                    "first N of the split; plain and the reasoner under test take all --n)")
    ap.add_argument("--report-only", action="store_true", help="no new answers: report what the records hold")
    ap.add_argument("--order", default="image_first", choices=("image_first", "prompt_first"),
                    help="every configuration's order (the trained reasoner must have been trained in it)")
    args = ap.parse_args(argv)
    from edgevr.benchlib.env import machine_info
    from edgevr.eval import EvalConfig, run_eval

    t0 = time.time()
    out, test, _ = open_split(args)
    base = EvalConfig(task="intentions", model=args.model, data=str(test), max_new_tokens=args.max_new_tokens,
                      order=args.order)
    cfgs = {"plain": replace(base, mode="baseline", reasoner=None),
            "duplicate": replace(base, mode="loop", ablation="duplicate_image", limit=args.control_n),
            "shipped": replace(base, mode="loop", reasoner="auto", limit=args.control_n),
            "trained": replace(base, mode="loop", reasoner=args.reasoner),
            # the reasoner under test fed the image's own encoding instead of the LLM's states: no language feedback
            "self_hint": replace(base, mode="loop", reasoner=args.reasoner, ablation="self_hint", limit=args.control_n),
            # the reasoner under test with pass 1 asking about another person of the scene (people split)
            "mismatched": replace(base, mode="loop", reasoner=args.reasoner, mismatched_question=True,
                                  limit=args.control_n),
            # the plain model after extra task training with the reasoner's parameter count (its LoRA merged)
            "plain_adapter": replace(base, model=args.plain_adapter or "", mode="baseline", reasoner=None,
                                     limit=args.control_n)}
    want = [c for c in args.configs.split(",") if c]
    bad = [c for c in want if c not in cfgs]
    if bad:
        raise SystemExit(f"unknown --configs {', '.join(bad)}; use {', '.join(CONFIGS)}")
    if {"trained", "self_hint", "mismatched"} & set(want) and not args.reasoner:
        raise SystemExit("the trained, self_hint and mismatched configs need --reasoner DIR")
    if "plain_adapter" in want and not args.plain_adapter:
        raise SystemExit("the plain_adapter config needs --plain-adapter DIR (training/mini/plain_adapter.py's model)")
    if "mismatched" in want and not args.people:
        raise SystemExit("the mismatched config asks about another person: it needs --people")
    if not args.report_only:
        for name in want:
            run_eval(replace(cfgs[name], out=str(out / name)), resume=(out / name / "records.jsonl").is_file(),
                     progress=sys.stderr.isatty())
    have = {n: records(out / n) for n in CONFIGS if (out / n / "records.jsonl").is_file()}
    rows, per = [], {}
    for name, recs in have.items():
        ids = sorted(recs, key=lambda i: int(i.split()[-1]))
        c = np.array([recs[i]["correct"] for i in ids])
        phrase = np.array([phrase_of(recs[i]["raw"]) == recs[i]["label"] for i in ids])
        letter_err = np.array([(phrase_of(recs[i]["raw"]) == recs[i]["label"]) and not recs[i]["correct"]
                               for i in ids])
        per[name] = {i: (bool(x), bool(y)) for i, x, y in zip(ids, c, phrase)}
        rows.append(dict(config=name, n=int(c.size), accuracy=round(float(c.mean()), 4),
                         ci=wilson(int(c.sum()), int(c.size)), phrase_accuracy=round(float(phrase.mean()), 4),
                         letter_error_given_phrase=round(float(letter_err.sum() / max(phrase.sum(), 1)), 4)))
    diffs = {}
    for a, b in (("plain", "trained"), ("duplicate", "trained"), ("shipped", "trained"), ("self_hint", "trained"),
                 ("mismatched", "trained"), ("plain_adapter", "trained"), ("plain", "duplicate"), ("plain", "shipped"),
                 ("plain", "self_hint"), ("plain", "mismatched"), ("plain", "plain_adapter")):
        if a in per and b in per:  # over the items both ran
            both = sorted(set(per[a]) & set(per[b]), key=lambda i: int(i.split()[-1]))
            (ca, pa), (cb, pb) = (np.array([per[x][i] for i in both]).T for x in (a, b))
            diffs[f"{b}_minus_{a}"] = dict(n=len(both), accuracy=paired_diff(ca, cb), phrase=paired_diff(pa, pb),
                                           disagree=round(float(np.mean(ca != cb)), 4))
    split = dict(synth_seed=args.seed, n=args.n, size=args.size, hard=args.hard, people=args.people, file=str(test))
    report = dict(model=args.model, reasoner=args.reasoner, plain_adapter=args.plain_adapter, split=split,
                  order=args.order, pass2_layout="user_turn", max_new_tokens=args.max_new_tokens, rows=rows, paired=diffs,
                  machine=machine_info("cpu"), command="python " + " ".join(sys.argv), wall_s=round(time.time() - t0, 1))
    md = ["| config | n | accuracy | 95% CI | phrase accuracy | wrong letter given the right phrase |",
          "|---|---|---|---|---|---|"]
    md += [f"| {r['config']} | {r['n']} | {r['accuracy']:.3f} | [{r['ci'][0]:.3f}, {r['ci'][1]:.3f}] | "
           f"{r['phrase_accuracy']:.3f} | {r['letter_error_given_phrase']:.3f} |" for r in rows]
    md += ["", "| paired (items resampled) | n | accuracy diff [95% CI] | phrase diff [95% CI] | items right under one only |",
           "|---|---|---|---|---|"]
    md += [f"| {k} | {v['n']} | {v['accuracy']['diff']:+.3f} [{v['accuracy']['ci'][0]:+.3f}, {v['accuracy']['ci'][1]:+.3f}] | "
           f"{v['phrase']['diff']:+.3f} [{v['phrase']['ci'][0]:+.3f}, {v['phrase']['ci'][1]:+.3f}] | {v['disagree']:.3f} |"
           for k, v in diffs.items()]
    verdict = layout_gate(rows, diffs) if args.gate else None
    if verdict:
        report["gate"] = verdict
        md += ["", f"gate (duplicate within 1 point of plain, letter error within plain's + 1 point): "
                   f"{'PASS' if verdict['pass'] else 'FAIL'} ({verdict['why']})"]
    write_results(args.json, report, "\n".join(md) + "\n")
    return 1 if verdict and not verdict["pass"] else 0


def layout_gate(rows: list[dict], diffs: dict) -> dict | None:
    """Issue 27's gate before stage 1: the backbone reads the two-image layout as well as one image."""
    by = {r["config"]: r for r in rows}
    if "plain" not in by or "duplicate" not in by:
        return None
    acc = diffs["duplicate_minus_plain"]["accuracy"]["diff"]
    letter = round(by["duplicate"]["letter_error_given_phrase"] - by["plain"]["letter_error_given_phrase"], 6)
    ok = round(acc, 6) >= -0.01 and letter <= 0.01  # the bounds included (rates are 4-decimal fractions)
    return {"pass": ok, "duplicate_minus_plain": acc, "letter_error_minus_plain": round(letter, 4),
            "n": diffs["duplicate_minus_plain"]["n"],
            "why": f"duplicate - plain {acc:+.3f}, letter error {letter:+.3f} on "
                   f"{diffs['duplicate_minus_plain']['n']} paired items"}


if __name__ == "__main__":
    raise SystemExit(main())
