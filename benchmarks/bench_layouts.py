"""The shipped mini-social model under both pass-2 layouts, on the held-out intention split of bench_mini
(synth seed 900, never used by training): the plain model, the duplicated image (= the untrained loop: its zero
unmerger adds no hint, so the re-encoding is the original exactly) and the loop with the shipped reasoner, each
in the paper's layout (both images in the user turn) and the suffix layout (the second image after the assistant
cue). Accuracy with Wilson intervals; paired differences (items resampled) against the plain model and between
the layouts.

    python benchmarks/bench_layouts.py --n 1000 --json benchmarks/results/mini_layouts_default.json
"""

from __future__ import annotations

import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_mini import open_split, paired_diff, records, split_parser, wilson, write_results  # noqa: E402

LAYOUTS = ("user_turn", "suffix")
ROWS = ("duplicate_image", "loop-image_first", "loop-prompt_first")


def main(argv=None) -> int:
    ap = split_parser(__doc__.splitlines()[0], "runs/mini-layouts")
    ap.add_argument("--rows", default=",".join(ROWS), help="layout-dependent rows (the plain model runs once)")
    args = ap.parse_args(argv)
    from edgevr.ablate import pick_rows, run_ablation
    from edgevr.benchlib.env import machine_info
    from edgevr.eval import EvalConfig

    t0 = time.time()
    out, test, (w, h) = open_split(args)
    cfg = EvalConfig(task="intentions", model=args.model, data=str(test), max_new_tokens=args.max_new_tokens)
    progress = sys.stderr.isatty()
    run_ablation(replace(cfg, out=str(out / "plain")), pick_rows("plain-image_first"), resume=True, progress=progress)
    runs = {("plain", "-"): out / "plain" / "plain-image_first"}
    for layout in LAYOUTS:
        lc = replace(cfg, pass2_layout=layout, out=str(out / layout))
        _, table = run_ablation(lc, pick_rows(args.rows), resume=True, progress=progress)
        runs.update({(t["row"], layout): out / layout / t["row"] for t in table})
    recs = {k: records(p) for k, p in runs.items()}
    ids = sorted(set.intersection(*(set(r) for r in recs.values())))
    correct = {k: np.array([recs[k][i]["correct"] for i in ids]) for k in recs}
    plain = correct[("plain", "-")]
    rows = []
    for (row, layout), c in correct.items():
        other = None if layout == "-" else ("suffix" if layout == "user_turn" else "user_turn")
        rows.append({"row": row, "pass2_layout": layout, "n": int(c.size), "accuracy": round(float(c.mean()), 4),
                     "ci": wilson(int(c.sum()), int(c.size)),
                     "vs_plain": None if layout == "-" else paired_diff(plain, c),
                     "user_turn_minus_suffix": paired_diff(correct[(row, "suffix")], c) if layout == "user_turn"
                     and (row, other) in correct else None})
    trained_vs_untrained = {layout: {"loop_minus_duplicate": paired_diff(correct[("duplicate_image", layout)],
                                                                         correct[("loop-image_first", layout)]),
                                     "answers_differ": round(float(np.mean(
                                         [recs[("duplicate_image", layout)][i]["parsed"]
                                          != recs[("loop-image_first", layout)][i]["parsed"] for i in ids])), 4)}
                            for layout in LAYOUTS
                            if {("duplicate_image", layout), ("loop-image_first", layout)} <= set(correct)}
    report = {"model": args.model, "trained_vs_untrained": trained_vs_untrained, "split": {"hard": args.hard, "synth_seed": 900, "n": args.n, "size": [w, h],
                                             "file": str(test)},
              "max_new_tokens": args.max_new_tokens, "rows": rows, "machine": machine_info("cpu"),
              "command": "python benchmarks/bench_layouts.py " + " ".join(argv if argv is not None else sys.argv[1:]),
              "wall_s": round(time.time() - t0, 1)}
    write_results(args.json, report, markdown(report))
    return 0


def _diff(d) -> str:
    return "-" if d is None else f"{d['diff']:+.3f} [{d['ci'][0]:+.3f}, {d['ci'][1]:+.3f}]"


def markdown(r: dict) -> str:
    sp = r["split"]
    lines = [f"# mini-social under both pass-2 layouts ({'hard' if sp['hard'] else 'default'} intention split, "
             f"synth seed {sp['synth_seed']}, n={sp['n']}, {sp['size'][0]}x{sp['size'][1]})", "",
             "| row | pass-2 layout | accuracy [95% CI] | vs plain, paired [95% CI] | user_turn - suffix, paired |",
             "|---|---|---|---|---|"]
    rows = r["rows"]
    for x in rows:
        lines.append(f"| {x['row']} | {x['pass2_layout']} | {x['accuracy']:.3f} [{x['ci'][0]:.3f}, {x['ci'][1]:.3f}] "
                     f"| {_diff(x['vs_plain'])} | {_diff(x['user_turn_minus_suffix'])} |")
    lines.append("")
    for layout, t in r.get("trained_vs_untrained", {}).items():
        lines.append(f"- {layout}: loop (shipped reasoner) - duplicate (untrained) {_diff(t['loop_minus_duplicate'])}; "
                     f"their answers differ on {t['answers_differ']:.1%} of items")
    lines += ["", "duplicate_image is also the untrained loop (a zero unmerger re-encodes the original exactly).",
              f"`{r['command']}`"]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
