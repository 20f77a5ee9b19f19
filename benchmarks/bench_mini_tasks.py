"""mini-social on the two other tasks of the paper's tables, in miniature: Mementos-style descriptions of
order-dependent synthetic sequences (edgevr.synth_seq) and the navigation simulator (edgevr.navsim).

    python benchmarks/bench_mini_tasks.py --out runs/mini-tasks --json benchmarks/results/mini_tasks.json

  mementos    `edgevr ablate --task mementos --data synthetic-order` rows plain / duplicated image / loop: the
              text overlap (ROUGE-L F1) with the reference; no judge model runs offline, so the judge column is n/a
  navigation  `edgevr ablate --task navigation` rows plain / loop: mean start and final distance to the goal,
              the share of replies that were no action, successes
Writes the JSON (both tables, the machine) and a markdown table beside it. The recipe trains neither task, so
these rows measure what the intention-trained model does out of its training distribution.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_mini import write_results  # noqa: E402

MEMENTOS_ROWS = "plain-image_first,duplicate_image,loop-image_first"
NAVIGATION_ROWS = "plain-image_first,loop-image_first"


def task_rows(table: list[dict], keys: list[str]) -> list[dict]:
    return [{"row": t["row"], "name": t["name"], "n": t["summary"]["n"], **{k: t["summary"].get(k) for k in keys}}
            for t in table]


def markdown(report: dict) -> str:
    def fmt(v, pattern):
        return "n/a" if v is None else pattern.format(v)

    m = report["machine"]
    lines = [f"# {report['model']} on Mementos-style sequences and navigation", "",
             f"Machine: {m.get('processor', '?')} ({m.get('cpus', '?')} CPUs), {m.get('threads', '?')} torch thread(s). Command: `{report['command']}`", "",
             f"## Mementos ({report['mementos']['sequences']} synthetic-order sequences, frames as one grid image)", "",
             "| row | n | judge score (1-5) | text overlap (ROUGE-L F1) |", "|---|---|---|---|"]
    lines += [f"| {r['name']} | {r['n']} | {fmt(r.get('mean_judge_score'), '{:.2f}')} | "
              f"{fmt(r.get('mean_overlap'), '{:.3f}')} |" for r in report["mementos"]["rows"]]
    nav = report["navigation"]
    lines += ["", f"## Navigation ({nav['episodes']} episodes x {nav['max_steps']} steps, navsim)", "",
              "| row | episodes | mean start distance (m) | mean final distance (m) | replies not an action | success |",
              "|---|---|---|---|---|---|"]
    lines += [f"| {r['name']} | {r['n']} | {fmt(r.get('mean_start_distance'), '{:.2f}')} | "
              f"{fmt(r.get('mean_final_distance'), '{:.2f}')} | {fmt(r.get('malformed_rate'), '{:.3f}')} | "
              f"{fmt(r.get('success_rate'), '{:.2f}')} |" for r in nav["rows"]]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="mini-social")
    ap.add_argument("--sequences", type=int, default=100)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--max-steps", type=int, default=10)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default="runs/mini-tasks")
    ap.add_argument("--json", required=True)
    args = ap.parse_args(argv)
    import torch

    from edgevr.ablate import pick_rows, run_ablation
    from edgevr.benchlib.env import machine_info
    from edgevr.eval import EvalConfig

    torch.set_num_threads(args.threads)
    t0, out, progress = time.time(), Path(args.out), sys.stderr.isatty()
    mem = EvalConfig(task="mementos", model=args.model, data="synthetic-order", synthetic_n=args.sequences,
                     out=str(out / "mementos"))
    _, mem_table = run_ablation(mem, pick_rows(MEMENTOS_ROWS), resume=True, progress=progress)
    nav = EvalConfig(task="navigation", model=args.model, episodes=args.episodes, max_steps=args.max_steps,
                     out=str(out / "navigation"))
    _, nav_table = run_ablation(nav, pick_rows(NAVIGATION_ROWS), resume=True, progress=progress)
    report = {"model": args.model, "command": " ".join(["python", "benchmarks/bench_mini_tasks.py", *(
              argv if argv is not None else sys.argv[1:])]),
              "mementos": {"sequences": args.sequences, "data": "synthetic-order",
                           "rows": task_rows(mem_table, ["mean_judge_score", "mean_overlap"])},
              "navigation": {"episodes": args.episodes, "max_steps": args.max_steps,
                             "rows": task_rows(nav_table, ["mean_start_distance", "mean_final_distance",
                                                           "malformed_rate", "success_rate"])},
              "machine": machine_info("cpu") | {"threads": args.threads}, "wall_s": round(time.time() - t0, 1)}
    write_results(args.json, report, markdown(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
