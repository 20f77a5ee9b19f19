"""navigation: the paper's protocol in the offline navsim room (or habitat-sim). A goal in words, the egocentric
view, a JSON reply {"action": ...} (constants.ACTIONS) moving navsim.STEP_M or turning navsim.TURN_DEG; metric:
the final distance to the goal averaged over episodes; malformed replies skip the step and are counted. Replies
are constrained to the action schema (edgevr.constraint) unless --free-text."""

from __future__ import annotations

import json
from pathlib import Path

from edgevr.answers import parse_action
from edgevr.constants import ACTIONS
from edgevr.errors import EdgevrError
from edgevr.eval.config import EvalConfig
from edgevr.eval.task import Context, Item, mean, timed_answer
from edgevr.navsim import STEP_M, SUCCESS_DISTANCE, TURN_DEG

_ACT = (f"Choose your next action: \"forward\" moves {STEP_M:g} m ahead, \"left\" and \"right\" turn {TURN_DEG:g} "
        "degrees, \"stay\" means you have arrived. Reply with JSON only, for example {{\"action\": \"forward\"}}.")
PROMPT = "You are a robot in a room. Your goal: {goal}. The image is your current camera view. " + _ACT
HISTORY_PROMPT = ("You are a robot in a room. Your goal: {goal}. The {n} images are your last {n} camera views, "
                  "oldest first; the last one is your current view. " + _ACT)


def prompt_for(goal_text: str, n_views: int) -> str:
    return (PROMPT if n_views == 1 else HISTORY_PROMPT).format(goal=goal_text, n=n_views)


def check_history_fits(ctx: Context, view, prompt: str) -> None:
    """A K-view prompt that the model's context cannot hold for two passes fails before the episode starts."""
    eng = ctx.engine
    if not hasattr(eng, "plan"):  # a scripted test engine
        return
    try:
        eng.plan([eng.preprocess(view)] * ctx.cfg.history, prompt, mode=ctx.cfg.mode)
    except EdgevrError as e:
        raise EdgevrError(f"--history {ctx.cfg.history}: {e}") from None


def read_episodes(path) -> list:
    """Navigation episodes as JSONL: {"goal": name, "start": [x, y, yaw_deg], "layout_seed": int, "goal_text"?}."""
    from edgevr.navsim import GOALS, Episode

    path = Path(path)
    if not path.is_file():
        raise EdgevrError(f"{path}: file not found")
    lines = path.read_text(encoding="utf-8").splitlines()
    if not any(line.strip() for line in lines):
        raise EdgevrError(f"{path}: file is empty")
    out = []
    for lineno, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
            goal, start = row["goal"], [float(v) for v in row["start"]]
            if len(start) != 3:
                raise ValueError("'start' must be [x, y, yaw_deg]")
            text = row.get("goal_text") or GOALS.get(goal) or f"go to the {goal}"
            out.append(Episode(goal, text, tuple(start), int(row.get("layout_seed", 0)), f"line {lineno}"))
        except (ValueError, KeyError, TypeError) as e:
            raise EdgevrError(f"{path}:{lineno}: bad episode ({e})") from None
    return out


def make_sim(cfg: EvalConfig, size):
    if cfg.sim == "habitat":
        from edgevr.navsim import HabitatSim

        goals = {k: tuple(v) for k, v in json.loads(Path(cfg.goals).read_text()).items()}
        return HabitatSim(cfg.scene, goals, size=size)
    from edgevr.navsim import NavSim

    return NavSim(size=size)


class Navigation:
    name = "navigation"
    unit = "episode"
    size = (320, 240)

    def check(self, cfg: EvalConfig) -> None:
        if cfg.episodes < 1 or cfg.max_steps < 1:
            raise EdgevrError(f"--episodes and --max-steps must be >= 1, got {cfg.episodes} and {cfg.max_steps}")
        if cfg.history < 1:
            raise EdgevrError(f"--history K needs K >= 1 (the views in the prompt), got {cfg.history}")
        if cfg.sim == "habitat" and not (cfg.scene and cfg.goals):
            raise EdgevrError("--sim habitat needs --scene SCENE and --goals GOALS.json ({name: [x, y]})")

    def items(self, cfg: EvalConfig, out: Path) -> tuple[list[Item], int]:
        from edgevr.navsim import make_episodes

        if cfg.data == "synthetic":
            episodes = make_episodes(cfg.episodes, cfg.data_seed)
        else:
            episodes = read_episodes(cfg.data)[:cfg.episodes]
        return [Item(ep.id or f"episode {i}", ep) for i, ep in enumerate(episodes)], 0

    def setup(self, ctx: Context, judge=None) -> None:
        from edgevr.constraint import Constraint, action_schema

        ctx.sim = make_sim(ctx.cfg, ctx.cfg.size or self.size)
        ctx.constraint = None if ctx.cfg.free_text else Constraint.json_schema(action_schema(ACTIONS))

    def run(self, ctx: Context, item: Item) -> dict:
        """max_steps steps, or fewer: when a step leaves the pose unchanged (stay, a blocked forward, a malformed
        reply) and the last K views are that same view, the next input is this one again, and greedy decoding
        gives the same reply for every remaining step, so the episode ends there and a malformed reply counts
        once for each step left. --history K: the last K views (fewer at the start) as one K-image prompt."""
        from edgevr.navsim import History

        ep, sim, cfg = item.data, ctx.sim, ctx.cfg
        sim.reset(ep)
        hist = History(cfg.history)
        hist.observe(sim)
        if cfg.history > 1:
            check_history_fits(ctx, hist.frames[0], prompt_for(ep.goal_text, cfg.history))
        start = sim.distance_to_goal()
        steps, malformed = [], 0
        for k in range(cfg.max_steps):
            views = hist.frames
            res, ms = timed_answer(ctx, views if cfg.history > 1 else views[0], prompt_for(ep.goal_text, len(views)),
                                   ctx.constraint)
            action = parse_action(res.answer)
            moved = sim.step(action) if action is not None else False
            malformed += action is None
            steps.append({"raw": res.answer, "action": action, "moved": moved, "latency_ms": round(ms, 3)}
                         | ({"views": len(views)} if cfg.history > 1 else {}))
            if not moved and hist.settled:
                if action is None:
                    malformed += cfg.max_steps - k - 1
                break
            hist.observe(sim, moved)
        final = sim.distance_to_goal()
        return {"id": item.id, "goal": ep.goal_name, "start": list(ep.start), "layout_seed": ep.layout_seed,
                "prompt": prompt_for(ep.goal_text, 1), "history": cfg.history, "steps": steps,
                "steps_run": len(steps), "max_steps": cfg.max_steps,
                "fixed_point": len(steps) < cfg.max_steps, "malformed": malformed, "start_distance": start,
                "final_distance": final, "success": final <= SUCCESS_DISTANCE}

    def summarize(self, cfg: EvalConfig, good: list[dict]) -> dict:
        s = {"mean_final_distance": mean(r["final_distance"] for r in good),
             "mean_start_distance": mean(r["start_distance"] for r in good),
             "malformed": sum(r["malformed"] for r in good), "steps": len(good) * cfg.max_steps}
        s["malformed_rate"] = s["malformed"] / s["steps"] if good else None
        s["constrained"] = not cfg.free_text
        s["success_rate"] = mean(float(r["success"]) for r in good)
        s["mean_latency_ms"] = mean(st["latency_ms"] for r in good for st in r["steps"])
        return s

    def describe(self, s: dict) -> str:
        return f"malformed={s['malformed']}/{s['steps']} steps" + ("" if s.get("constrained", True) else " (free text)")


TASK = Navigation()
