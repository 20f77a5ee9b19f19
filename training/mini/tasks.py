"""Training rows for the paper's two other tasks, in the evals' own form (issue 27 item 7), torch-free:

  navigation  expert rollouts (edgevr.navsim.Expert, the simulator's true state) in navsim episodes: per step the
              view(s) the navigation eval would show at that pose (--history K: the last K, as the eval keeps them),
              the eval's prompt (prompt_for) and the expert's action as the JSON the eval's schema constrains replies
              to (json.dumps layout: {"action": "forward"}); only rollouts that end in "stay" inside the success
              radius are kept
  sequences   edgevr.synth_seq sequences: the frames as the mementos eval's grid image (--frames grid, its
              compose_grid), its prompt, the reference description as the answer

Rows are the generic training JSONL ({"image" or "images", "question", "answer"} + provenance fields that the
reader ignores), images relative to the file. Seeds: training TRAIN_SEED + s, validation VAL_SEED + s (s: 0-99);
the evals' synthetic data comes from --data-seed (default 0; benchmarks/bench_mini_tasks.py uses the default), and
seeds below TRAIN_SEED are refused here so that no eval seed can be trained on.
"""

from __future__ import annotations

import json
from pathlib import Path

TRAIN_SEED, VAL_SEED = 1000, 2000  # + the run's seed (0-99)
EVAL_SIZE = (320, 240)  # the navigation views' and mementos frames' default size (Navigation.size, Mementos.size)


def check_seed(seed: int) -> None:
    from edgevr.errors import EdgevrError

    if seed < TRAIN_SEED:
        raise EdgevrError(f"tasks: seed {seed} is below {TRAIN_SEED}: seeds 0-{TRAIN_SEED - 1} are the evals' "
                          f"--data-seed range, never trained on")


def action_json(action: str) -> str:
    return json.dumps({"action": action})


def write_rows(path: Path, rows: list[dict]) -> None:
    path.write_text("".join(json.dumps(r, ensure_ascii=False) + "\n" for r in rows), encoding="utf-8")


def rollout(sim, episode, history: int = 1, max_steps: int = 100, save=None) -> tuple[list[dict], bool]:
    """One expert episode as the navigation eval runs it (Navigation.run's loop over navsim.History's window of
    views): rows of (view paths, prompt, answer) and whether it ended in "stay" within the success radius.
    save(image, n) stores the n-th distinct view and returns its path (default: the PIL image itself)."""
    from edgevr.eval.navigation import prompt_for
    from edgevr.navsim import Expert, History

    save = save or (lambda im, n: im)
    sim.reset(episode)
    expert, hist, saved = Expert(sim.room, episode.goal_name), History(history), {}
    hist.observe(sim)

    def stored(im):  # each rendered view once (the dict keeps the image alive, so its id stays its own)
        if id(im) not in saved:
            saved[id(im)] = (im, save(im, len(saved)))
        return saved[id(im)][1]

    rows = []
    for k in range(max_steps):
        action = expert.act(*sim.pose)
        views = [stored(im) for im in hist.frames]
        rows.append({"images": views, "question": prompt_for(episode.goal_text, len(views)),
                     "answer": action_json(action), "action": action, "step": k})
        moved = sim.step(action)
        if not moved and hist.settled:
            return rows, action == "stay" and sim.success()
        hist.observe(sim, moved)
    return rows, False


def navigation_rows(out: Path, name: str, episodes: int, seed: int, size=EVAL_SIZE, history: int = 1,
                    max_steps: int = 100) -> dict:
    """OUT/nav_NAME.jsonl and OUT/images/nav/: expert rollouts of navsim.make_episodes(episodes, seed)."""
    from edgevr.navsim import NavSim, make_episodes

    check_seed(seed)
    (out / "images" / "nav").mkdir(parents=True, exist_ok=True)
    sim, rows, dropped = NavSim(size=size), [], []
    for ep in make_episodes(episodes, seed):
        def save(im, step, ep=ep):
            rel = f"images/nav/{ep.id}_{step}.png"
            im.save(out / rel, format="PNG")
            return rel

        got, ok = rollout(sim, ep, history, max_steps, save)
        if not ok:
            dropped.append(ep.id)
            continue
        for r in got:
            views = r.pop("images")
            rows.append((({"image": views[0]} if len(views) == 1 else {"images": views})
                         | r | {"episode": ep.id, "layout_seed": ep.layout_seed}))
    write_rows(out / f"nav_{name}.jsonl", rows)
    return {"episodes": episodes, "seed": seed, "rows": len(rows), "history": history, "dropped": dropped,
            "actions": {a: sum(r["action"] == a for r in rows) for a in ("forward", "left", "right", "stay")}}


def sequence_row(s) -> tuple:
    """(grid image, prompt, answer) of a synth_seq Sequence as the mementos eval (--frames grid) sends it."""
    from edgevr.eval.mementos import PROMPT, compose_grid

    return compose_grid(s.frames), PROMPT.format(n=len(s.frames)), s.description


def sequence_rows(out: Path, name: str, n: int, seed: int, size=EVAL_SIZE) -> dict:
    """OUT/seq_NAME.jsonl and OUT/images/seq/: synth_seq.make_sequence(i, seed) for i < n."""
    from edgevr.synth_seq import make_sequence

    check_seed(seed)
    (out / "images" / "seq").mkdir(parents=True, exist_ok=True)
    rows = []
    for i in range(n):
        s = make_sequence(i, seed, size)
        grid, prompt, answer = sequence_row(s)
        rel = f"images/seq/{s.id}.png"
        grid.save(out / rel, format="PNG")
        rows.append({"image": rel, "question": prompt, "answer": answer, "sequence": s.id, "n_frames": len(s.frames)})
    write_rows(out / f"seq_{name}.jsonl", rows)
    return {"sequences": n, "seed": seed, "rows": len(rows)}


def make_task_data(out: Path, episodes: int, sequences: int, val: int, seed: int = 0, size=EVAL_SIZE,
                   history: int = 1) -> dict:
    """Both tasks' train and validation rows under out (val: validation episodes and sequences); done once per
    setting (out/done.json)."""
    out = Path(out)
    want = {"episodes": episodes, "sequences": sequences, "val": val, "seed": seed, "size": list(size),
            "history": history}
    done = out / "done.json"
    if done.is_file() and json.loads(done.read_text()).get("want") == want:
        return json.loads(done.read_text())["sizes"]
    out.mkdir(parents=True, exist_ok=True)
    sizes = {"nav_train": navigation_rows(out, "train", episodes, TRAIN_SEED + seed, size, history),
             "nav_val": navigation_rows(out, "val", val, VAL_SEED + seed, size, history),
             "seq_train": sequence_rows(out, "train", sequences, TRAIN_SEED + seed, size),
             "seq_val": sequence_rows(out, "val", val, VAL_SEED + seed, size)}
    done.write_text(json.dumps({"want": want, "sizes": sizes}, indent=1) + "\n")
    return sizes
