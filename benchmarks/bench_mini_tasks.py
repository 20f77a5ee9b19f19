"""mini-social on the two other tasks of the paper's tables, in miniature: Mementos-style descriptions of
order-dependent synthetic sequences (edgevr.synth_seq) and the navigation simulator (edgevr.navsim).

    python benchmarks/bench_mini_tasks.py --out runs/mini-tasks --json benchmarks/results/mini_tasks.json
    python benchmarks/bench_mini_tasks.py --model runs/tasks/model --reasoner edgevr/models/mini-social/reasoner \
        --max-steps 30 --out runs/tasks-bench --json benchmarks/results/mini_tasks_continued.json
        # training/mini/tasks_continue.py's model; the loop rows with the shipped reasoner

  mementos    `edgevr ablate --task mementos --data synthetic-order` rows plain / duplicated image / loop: the score
              of the rule judge (`--judge-model rules`, edgevr.judge.RuleJudge: deterministic rules reading the
              order of synth_seq's events, not an LLM judge) and the text overlap (ROUGE-L F1) with the reference;
              --max-new-tokens 48 by default (mini-social's tokenizer spends up to 35 tokens on a reference)
  navigation  `edgevr ablate --task navigation` rows plain / loop: mean start and final distance to the goal,
              the share of replies that were no action, successes; and the expert (edgevr.navsim.Expert, the
              simulator's true state, no model) on the same episodes and steps, for reference
Writes the JSON (both tables, the machine) and a markdown table beside it. The shipped recipe trains neither task,
so its rows measure what the intention-trained model does out of its training distribution.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_mini import paired_diff, write_results  # noqa: E402

MEMENTOS_ROWS = "plain-image_first,duplicate_image,loop-image_first"
NAVIGATION_ROWS = "plain-image_first,loop-image_first"


def task_rows(table: list[dict], keys: list[str]) -> list[dict]:
    return [{"row": t["row"], "name": t["name"], "n": t["summary"]["n"], **{k: t["summary"].get(k) for k in keys}}
            for t in table]


def expert_row(episodes: int, max_steps: int, seed: int) -> dict:
    """edgevr.navsim.Expert on the navigation rows' episodes, run as the eval runs a model (ending at "stay")."""
    from edgevr.navsim import Expert, NavSim, make_episodes

    sim, start, final, success = NavSim(size=(8, 8)), [], [], []  # the expert never looks at the view
    for ep in make_episodes(episodes, seed):
        sim.reset(ep)
        expert, d0 = Expert(sim.room, ep.goal_name), sim.distance_to_goal()
        for _ in range(max_steps):
            if not sim.step(expert.act(*sim.pose)):
                break
        start.append(d0)
        final.append(sim.distance_to_goal())
        success.append(float(sim.success()))
    return {"row": "expert", "name": "expert (simulator state, no model)", "n": episodes,
            "mean_start_distance": sum(start) / episodes, "mean_final_distance": sum(final) / episodes,
            "malformed_rate": 0.0, "success_rate": sum(success) / episodes}


def paired(base: Path, table: list[dict], metric: str, pairs: list[tuple[str, str]]) -> dict:
    """b - a per item (sequence or episode, matched by id) over the items both rows ran, with a percentile-bootstrap
    95% interval (items resampled); None scores (unparsed judge replies) drop the item."""
    import numpy as np

    recs = {t["row"]: {r["id"]: r.get(metric) for r in (json.loads(x) for x in
                                                      (base / t["row"] / "records.jsonl").read_text().splitlines())}
            for t in table}
    out = {}
    for a, b in pairs:
        if a in recs and b in recs:
            ids = [i for i in recs[a] if i in recs[b] and recs[a][i] is not None and recs[b][i] is not None]
            va, vb = (np.array([float(recs[x][i]) for i in ids]) for x in (a, b))
            out[f"{b} - {a}"] = dict(n=len(ids), **paired_diff(va, vb))
    return out


def markdown(report: dict) -> str:
    def fmt(v, pattern):
        return "n/a" if v is None else pattern.format(v)

    m = report["machine"]
    lines = [f"# {report['model']} on Mementos-style sequences and navigation", "",
             f"Machine: {m.get('processor', '?')} ({m.get('cpus', '?')} CPUs), {m.get('threads', '?')} torch thread(s). Command: `{report['command']}`", "",
             f"## Mementos ({report['mementos']['sequences']} synthetic-order sequences, frames as one grid image)", "",
             f"Judge: {report['mementos'].get('judge') or 'none'}.", "",
             "| row | n | judge score (1-5) | text overlap (ROUGE-L F1) |", "|---|---|---|---|"]
    lines += [f"| {r['name']} | {r['n']} | {fmt(r.get('mean_judge_score'), '{:.2f}')} | "
              f"{fmt(r.get('mean_overlap'), '{:.3f}')} |" for r in report["mementos"]["rows"]]
    lines += _paired_lines(report["mementos"].get("paired", {}), "judge score")
    nav = report["navigation"]
    lines += ["", f"## Navigation ({nav['episodes']} episodes x {nav['max_steps']} steps, navsim)", "",
              "| row | episodes | mean start distance (m) | mean final distance (m) | replies not an action | success |",
              "|---|---|---|---|---|---|"]
    lines += [f"| {r['name']} | {r['n']} | {fmt(r.get('mean_start_distance'), '{:.2f}')} | "
              f"{fmt(r.get('mean_final_distance'), '{:.2f}')} | {fmt(r.get('malformed_rate'), '{:.3f}')} | "
              f"{fmt(r.get('success_rate'), '{:.2f}')} |" for r in nav["rows"]]
    lines += _paired_lines(nav.get("paired", {}), "final distance (m)")
    return "\n".join(lines) + "\n"


def _paired_lines(pairs: dict, what: str) -> list[str]:
    if not pairs:
        return []
    return ["", f"| paired (items resampled) | n | {what} diff [95% CI] |", "|---|---|---|"] + [
        f"| {k} | {v['n']} | {v['diff']:+.3f} [{v['ci'][0]:+.3f}, {v['ci'][1]:+.3f}] |" for k, v in pairs.items()]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="mini-social", help="a preset, shipped model or checkpoint directory")
    ap.add_argument("--reasoner", default="auto", help="the loop rows' reasoner (auto: a shipped model's own; a "
                    "checkpoint needs a directory, e.g. edgevr/models/mini-social/reasoner)")
    ap.add_argument("--judge", default="rules", choices=("rules", "none"), help="mementos judge: the rule judge")
    ap.add_argument("--max-new-tokens", type=int, default=48, help="mementos replies")
    ap.add_argument("--sequences", type=int, default=100)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--max-steps", type=int, default=10)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--plain-adapter", default=None, help="a plain + adapter control's merged model (edgevr train "
                    "--plain-adapter's OUT/model): its plain rows, paired against plain and the loop")
    ap.add_argument("--out", default="runs/mini-tasks")
    ap.add_argument("--json", required=True)
    args = ap.parse_args(argv)
    import torch

    from edgevr.ablate import pick_rows, run_ablation
    from edgevr.benchlib.env import machine_info
    from edgevr.eval import EvalConfig, run_eval
    from edgevr.eval.mementos import judge_label

    torch.set_num_threads(args.threads)
    t0, out, progress = time.time(), Path(args.out), sys.stderr.isatty()
    judge = None if args.judge == "none" else args.judge
    mem = EvalConfig(task="mementos", model=args.model, reasoner=args.reasoner, data="synthetic-order",
                     synthetic_n=args.sequences, judge_model=judge, max_new_tokens=args.max_new_tokens,
                     out=str(out / "mementos"))
    mem_dir, mem_table = run_ablation(mem, pick_rows(MEMENTOS_ROWS), resume=True, progress=progress)
    nav = EvalConfig(task="navigation", model=args.model, reasoner=args.reasoner, episodes=args.episodes,
                     max_steps=args.max_steps, out=str(out / "navigation"))
    nav_dir, nav_table = run_ablation(nav, pick_rows(NAVIGATION_ROWS), resume=True, progress=progress)
    pairs = {"mementos": [("plain-image_first", "loop-image_first"), ("duplicate_image", "loop-image_first"),
                          ("plain-image_first", "duplicate_image")],
             "navigation": [("plain-image_first", "loop-image_first")]}
    if args.plain_adapter:
        for cfg, d, table in ((mem, mem_dir, mem_table), (nav, nav_dir, nav_table)):
            rc = replace(cfg, model=args.plain_adapter, mode="baseline", reasoner=None, out=str(d / "plain_adapter"))
            table.append({"row": "plain_adapter", "name": "plain + adapter (LoRA at the reasoner's size, merged)",
                          "summary": run_eval(rc, resume=True, progress=progress)})
            pairs[cfg.task] += [("plain-image_first", "plain_adapter"), ("plain_adapter", "loop-image_first")]
    nav_rows = task_rows(nav_table, ["mean_start_distance", "mean_final_distance", "malformed_rate", "success_rate"])
    report = {"model": args.model, "plain_adapter": args.plain_adapter, "command": " ".join(["python", "benchmarks/bench_mini_tasks.py", *(
              argv if argv is not None else sys.argv[1:])]),
              "reasoner": args.reasoner,
              "mementos": {"sequences": args.sequences, "data": "synthetic-order", "judge": judge_label(mem),
                           "max_new_tokens": args.max_new_tokens,
                           "rows": task_rows(mem_table, ["mean_judge_score", "mean_overlap"]),
                           "paired": paired(mem_dir, mem_table, "judge_score", pairs["mementos"])},
              "navigation": {"episodes": args.episodes, "max_steps": args.max_steps,
                             "rows": nav_rows + [expert_row(args.episodes, args.max_steps, nav.data_seed)],
                             "paired": paired(nav_dir, nav_table, "final_distance", pairs["navigation"])},
              "machine": machine_info("cpu") | {"threads": args.threads}, "wall_s": round(time.time() - t0, 1)}
    write_results(args.json, report, markdown(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
