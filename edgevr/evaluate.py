"""`edgevr eval`: the paper's three robotics tasks (and the CLI of `edgevr ablate` / `edgevr report`, which
live in edgevr.report).

  intentions  4-option multiple choice over a social scene; accuracy, unparsed replies counted apart,
              per-behaviour accuracy when rows carry a `label`. `--data synthetic`: the test split of
              edgevr.synth (the same rows `edgevr data synth` writes to test.jsonl for that n and seed).
  mementos    a sequence of frames -> an open description, scored 1-5 by a judge (`--judge-model`: a local
              model run through edgevr; `--judge-url`: an OpenAI-compatible server) and always by a
              deterministic text overlap (ROUGE-L F1, labelled as not the paper's metric). Frames are composed
              into one grid image. `--data synthetic`: navsim sequences (see synthetic_mementos).
  navigation  the paper's protocol in the offline navsim room (or habitat-sim): a goal in words, the
              egocentric view, a JSON reply {"action": stay|forward|left|right}; forward 0.25 m, turns 15
              degrees; metric: final distance to the goal averaged over episodes; malformed replies skip the
              step and are counted.

Greedy decoding everywhere. A run directory (--out) holds
  config.json    the settings, checked by --resume
  records.jsonl  one object per sample (per episode for navigation), appended and flushed one by one, so
                 Ctrl-C keeps what is done and --resume continues; without --resume the file starts afresh
  summary.json   the metric over the records of this run's samples (also written to --json PATH)
  data/          generated data for --data synthetic
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import sys
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path

from edgevr.answers import parse_action, parse_choice, parse_judge_score
from edgevr.errors import EdgevrError
from edgevr.judge import JUDGE_SYSTEM, OVERLAP_METRIC, HttpJudge, build_judge_prompt, overlap_score

TASKS = ("intentions", "mementos", "navigation")
METRICS = {"intentions": "accuracy", "mementos": "mean_judge_score", "navigation": "mean_final_distance"}


@dataclass
class EvalConfig:
    task: str
    model: str = "tiny-qwen2.5-vl"
    reasoner: str = "random:0"
    mode: str = "loop"
    tau: float = 0.9
    order: str = "image_first"
    ablation: str | None = None
    dtype: str = "fp32"
    quant: str = "none"
    seed: int = 0  # weight seed of a preset
    backend: str = "torch"
    artifact: str | None = None
    data: str = "synthetic"
    data_seed: int = 0
    synthetic_n: int | None = None  # None: the task's default (see synthetic_n_default)
    size: tuple[int, int] | None = None  # generated images / navigation views; None: the task's default
    max_new_tokens: int = 32
    skip_bad: bool = False
    out: str = ""
    limit: int | None = None
    # mementos
    frames: str = "grid"
    judge_model: str | None = None
    judge_url: str | None = None
    judge_name: str = "default"
    # navigation
    episodes: int = 20
    max_steps: int = 30
    sim: str = "navsim"
    scene: str | None = None
    goals: str | None = None


# Settings that may change between a run and its --resume.
RESUMABLE = {"out", "limit", "skip_bad", "episodes"}


def default_out(cfg: EvalConfig) -> str:
    name = Path(cfg.model).name if cfg.backend == "torch" else Path(cfg.artifact or "artifact").name
    parts = [name, cfg.mode] + ([cfg.order] if cfg.order != "image_first" else []) + (
        [cfg.ablation] if cfg.ablation else [])
    return str(Path("runs") / cfg.task / "-".join(parts))


def check_config(cfg: EvalConfig) -> None:
    if cfg.task not in TASKS:
        raise EdgevrError(f"unknown task {cfg.task!r}; use one of {', '.join(TASKS)}")
    if cfg.limit is not None and cfg.limit < 1:
        raise EdgevrError(f"--limit must be >= 1, got {cfg.limit}")
    if cfg.max_new_tokens < 1:
        raise EdgevrError(f"--max-new-tokens must be >= 1, got {cfg.max_new_tokens}")
    if cfg.backend == "onnx" and not cfg.artifact:
        raise EdgevrError("--backend onnx needs --artifact DIR (an `edgevr export` artifact)")
    if cfg.task == "mementos":
        if cfg.frames == "multi":
            raise EdgevrError("--frames multi: the runtime takes one image per prompt today; use --frames grid")
        if cfg.judge_model and cfg.judge_url:
            raise EdgevrError("pass one judge: --judge-model or --judge-url")
    if cfg.task == "navigation":
        if cfg.episodes < 1 or cfg.max_steps < 1:
            raise EdgevrError(f"--episodes and --max-steps must be >= 1, got {cfg.episodes} and {cfg.max_steps}")
        if cfg.sim == "habitat" and not (cfg.scene and cfg.goals):
            raise EdgevrError("--sim habitat needs --scene SCENE and --goals GOALS.json ({name: [x, y]})")


# --- engines and judges ---------------------------------------------------------------------------------------
def torch_engine(cfg: EvalConfig, bb=None):
    """An Engine for cfg; pass bb to share one loaded backbone between several configs (edgevr ablate)."""
    from edgevr.backbones import load_backbone
    from edgevr.reasoner import resolve_reasoner
    from edgevr.runtime import Engine

    if bb is None:
        bb = load_backbone(cfg.model, dtype=cfg.dtype, seed=cfg.seed, quant=cfg.quant)
    spec = None if cfg.ablation == "duplicate_image" or cfg.mode == "baseline" else cfg.reasoner
    return Engine(bb, resolve_reasoner(spec, bb, no_mlp=cfg.ablation == "no_mlp"), cfg.order, cfg.ablation)


def adopt_artifact_layout(cfg: EvalConfig) -> None:
    """An artifact has its order and ablation built in: the run takes them (and refuses other explicit ones)."""
    from edgevr.deploy import load_manifest

    m = load_manifest(cfg.artifact, check_hashes=False)
    order, ablation = m.get("order", "image_first"), m.get("ablation")
    if (cfg.order != "image_first" and cfg.order != order) or (cfg.ablation and cfg.ablation != ablation):
        raise EdgevrError(f"{cfg.artifact} was exported with order {order}, ablation {ablation}; re-export it for "
                          f"order {cfg.order}, ablation {cfg.ablation}")
    cfg.order, cfg.ablation = order, ablation


def load_engine(cfg: EvalConfig):
    """Anything with answer(pil, prompt, mode, tau, max_new_tokens) -> Result."""
    if cfg.backend == "onnx":
        try:
            from edgevr.deploy import DeployEngine
        except ModuleNotFoundError as e:
            if e.name != "edgevr.deploy":
                raise
            raise EdgevrError("--backend onnx: edgevr.deploy is not part of this install") from None
        return DeployEngine(cfg.artifact)
    return torch_engine(cfg)


BLANK_SIDE = 56  # the smallest image every preset's processor accepts without upscaling tricks


@dataclass
class LocalJudge:
    """The judge prompt answered by any model edgevr can load, in baseline mode (one greedy pass, no reasoner).
    The runtime's prompts always carry one image, so the judge gets a blank mid-grey square and is told to
    ignore it; everything it needs is in the text."""

    engine: object
    name: str = ""
    max_new_tokens: int = 16

    @classmethod
    def load(cls, model: str, dtype: str = "fp32", seed: int = 0) -> "LocalJudge":
        from edgevr.runtime import Engine

        return cls(Engine.load(model, reasoner=None, dtype=dtype, seed=seed), name=model)

    def complete(self, prompt: str) -> str:
        from PIL import Image

        blank = Image.new("RGB", (BLANK_SIDE, BLANK_SIDE), (128, 128, 128))
        text = f"{JUDGE_SYSTEM} The image is blank: ignore it.\n\n{prompt}"
        return self.engine.answer(blank, text, mode="baseline", max_new_tokens=self.max_new_tokens).answer

    def score(self, prediction: str, reference: str) -> int | None:
        return parse_judge_score(self.complete(build_judge_prompt(prediction, reference)))


def load_judge(cfg: EvalConfig):
    if cfg.judge_model:
        return LocalJudge.load(cfg.judge_model, dtype=cfg.dtype)
    if cfg.judge_url:
        return HttpJudge(cfg.judge_url, cfg.judge_name, api_key=os.environ.get("EDGEVR_JUDGE_API_KEY"))
    return None


def judge_label(cfg: EvalConfig) -> str | None:
    if cfg.judge_model:
        return f"local:{cfg.judge_model}"
    if cfg.judge_url:
        return f"http:{cfg.judge_url} ({cfg.judge_name})"
    return None


# --- items -------------------------------------------------------------------------------------------------
@dataclass
class Item:
    id: str
    data: object  # the task's record: IntentionRecord, MementosRecord or navsim Episode
    bad: str | None = None


def _line_id(source_line: str) -> str:
    return "line " + source_line.rsplit(":", 1)[1]


def synthetic_n_default(task: str) -> int:
    return {"intentions": 1000, "mementos": 100}.get(task, 0)


def synthetic_intentions(out_dir: Path, n: int, seed: int, size, limit: int | None = None) -> Path:
    """The test split of edgevr.synth for (n, seed), written as test.jsonl + images/ under out_dir; only the
    test rows (the first `limit` of them) are rendered, and they equal write_dataset's test.jsonl rows."""
    from edgevr.synth import make_sample, split_indices

    if n < 10:
        raise EdgevrError(f"--synthetic-n must be >= 10 so that the test split (10%) is not empty, got {n}")
    test = split_indices(n, seed)["test"][:limit]
    (out_dir / "images").mkdir(parents=True, exist_ok=True)
    rows = []
    for i in test:
        s = make_sample(i, seed, size)
        rel = f"images/{s.id}.png"
        s.image.save(out_dir / rel, format="PNG")
        rows.append(json.dumps(s.row(rel), ensure_ascii=False))
    path = out_dir / "test.jsonl"
    path.write_text("".join(r + "\n" for r in rows), encoding="utf-8")
    return path


# Motion programs of the synthetic Mementos-style sequences: (action, repeats) segments, one frame after each.
PROGRAMS = [
    [("left", 3), ("forward", 4), ("forward", 4)],
    [("right", 3), ("forward", 4), ("forward", 4)],
    [("forward", 4), ("left", 6), ("forward", 4)],
    [("forward", 4), ("right", 6), ("forward", 4)],
    [("left", 6), ("left", 6), ("forward", 4)],
    [("right", 6), ("right", 6), ("forward", 4)],
]
_SEGMENT = {"left": "turns left by about {deg} degrees", "right": "turns right by about {deg} degrees",
            "forward": "moves forward about {m:g} m", "blocked": "tries to move forward but is blocked"}


def _in_view(room, x: float, y: float, yaw: float, half_fov: float = 45.0) -> list[str]:
    """Goal objects within the field of view, nearest first (occlusion ignored)."""
    seen = []
    for t in room.things:
        if not t.name:
            continue
        bearing = (math.degrees(math.atan2(t.y - y, t.x - x)) - yaw + 180.0) % 360.0 - 180.0
        if abs(bearing) <= half_fov:
            seen.append((math.hypot(t.x - x, t.y - y), t.name))
    return [name for _, name in sorted(seen)]


def _describe(names: list[str]) -> str:
    if not names:
        return "none of the coloured objects"
    names = [f"the {n}" for n in names]
    return names[0] if len(names) == 1 else ", ".join(names[:-1]) + " and " + names[-1]


def synthetic_mementos(out_dir: Path, n: int, seed: int, size, limit: int | None = None) -> Path:
    """Mementos-style rows from navsim: a robot in a furnished room follows a scripted motion program; the
    frames are the view at the start and after each segment; the description is templated from the program
    and the goal objects in view at the first and last frame (by bearing, occlusion ignored)."""
    from edgevr.navsim import STEP_M, TURN_DEG, NavSim, make_episodes

    n = n if limit is None else min(n, limit)
    episodes = make_episodes(n, seed)
    sim = NavSim(size=size)
    rng = random.Random(f"edgevr-mementos:{seed}")
    (out_dir / "frames").mkdir(parents=True, exist_ok=True)
    rows = []
    for i, ep in enumerate(episodes):
        sim.reset(ep)
        program = PROGRAMS[rng.randrange(len(PROGRAMS))]
        frames = [sim.render()]
        first = _in_view(sim.room, *sim.pose)
        said = []
        for action, k in program:
            moved = sum(sim.step(action) for _ in range(k))
            if action == "forward":
                said.append(_SEGMENT["blocked"] if moved == 0 else _SEGMENT["forward"].format(m=moved * STEP_M))
            else:
                said.append(_SEGMENT[action].format(deg=int(k * TURN_DEG)))
            frames.append(sim.render())
        last = _in_view(sim.room, *sim.pose)
        text = (f"The robot starts in a room with {_describe(first)} in view. It "
                + ", then ".join(said) + f". At the end it sees {_describe(last)}.")
        paths = []
        for j, f in enumerate(frames):
            rel = f"frames/seq{i:05d}_{j}.png"
            f.save(out_dir / rel, format="PNG")
            paths.append(rel)
        rows.append(json.dumps({"images": paths, "description": text}))
    path = out_dir / "mementos.jsonl"
    path.write_text("".join(r + "\n" for r in rows), encoding="utf-8")
    return path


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
        where = f"{path}:{lineno}"
        try:
            row = json.loads(line)
            goal, start = row["goal"], [float(v) for v in row["start"]]
            if len(start) != 3:
                raise ValueError("'start' must be [x, y, yaw_deg]")
            text = row.get("goal_text") or GOALS.get(goal) or f"go to the {goal}"
            out.append(Episode(goal, text, tuple(start), int(row.get("layout_seed", 0)), f"line {lineno}"))
        except (ValueError, KeyError, TypeError) as e:
            raise EdgevrError(f"{where}: bad episode ({e})") from None
    return out


def load_items(cfg: EvalConfig, out: Path) -> tuple[list[Item], int]:
    """(items, rows skipped by the reader)."""
    from edgevr.datasets import read_intentions, read_mementos

    synthetic = cfg.data == "synthetic"
    n = cfg.synthetic_n or synthetic_n_default(cfg.task)
    if cfg.task == "intentions":
        path = synthetic_intentions(out / "data", n, cfg.data_seed, cfg.size or (640, 360),
                                    cfg.limit) if synthetic else cfg.data
        loaded = read_intentions(path, skip_bad=cfg.skip_bad)
        return [Item(_line_id(r.source_line), r) for r in loaded], loaded.skipped
    if cfg.task == "mementos":
        path = synthetic_mementos(out / "data", n, cfg.data_seed, cfg.size or (320, 240),
                                  cfg.limit) if synthetic else cfg.data
        loaded = read_mementos(path, skip_bad=cfg.skip_bad)
        return [Item(_line_id(r.source_line), r) for r in loaded], loaded.skipped
    from edgevr.navsim import make_episodes

    episodes = make_episodes(cfg.episodes, cfg.data_seed) if synthetic else read_episodes(cfg.data)[:cfg.episodes]
    return [Item(ep.id or f"episode {i}", ep) for i, ep in enumerate(episodes)], 0


# --- one sample per task ------------------------------------------------------------------------------------
@dataclass
class Context:
    cfg: EvalConfig
    engine: object
    judge: object = None
    sim: object = None


def _answer(ctx: Context, image, prompt: str) -> tuple[object, float]:
    t = time.perf_counter()
    res = ctx.engine.answer(image, prompt, mode=ctx.cfg.mode, tau=ctx.cfg.tau, max_new_tokens=ctx.cfg.max_new_tokens)
    return res, (time.perf_counter() - t) * 1e3


def _result_fields(res, ms: float) -> dict:
    return {"skipped_pass2": res.skipped_pass2, "first_token_prob": res.first_token_prob,
            "latency_ms": round(ms, 3)}


def _image(path, where: str):
    from edgevr.datasets import load_image

    try:
        return load_image(path)
    except EdgevrError as e:
        raise BadSample(f"{where}: {e}") from None


class BadSample(Exception):
    """A sample that cannot be run (e.g. an image that does not decode): an error, or a counted skip."""


def run_intention(ctx: Context, item: Item) -> dict:
    from edgevr.synth import format_mcq

    r = item.data
    image = _image(r.image_path, r.source_line)
    prompt = format_mcq(r.question, r.options)
    res, ms = _answer(ctx, image, prompt)
    parsed = parse_choice(res.answer, r.options)
    return {"id": item.id, "source": r.source_line, "image": str(r.image_path), "prompt": prompt, "raw": res.answer,
            "parsed": parsed, "parsed_letter": None if parsed is None else chr(65 + parsed), "answer": r.answer,
            "correct": parsed == r.answer, "label": r.label, **_result_fields(res, ms)}


MEMENTOS_PROMPT = ("These are {n} frames from a robot's camera, in order from left to right and top to bottom. "
                   "Describe what happens in the sequence.")


def compose_grid(frames, gap: int = 4):
    """Frames (resized to the first one's size) in a near-square grid, row-major, on white."""
    from PIL import Image

    w, h = frames[0].size
    cols = math.ceil(math.sqrt(len(frames)))
    rows = math.ceil(len(frames) / cols)
    grid = Image.new("RGB", (cols * w + (cols - 1) * gap, rows * h + (rows - 1) * gap), (255, 255, 255))
    for k, f in enumerate(frames):
        f = f if f.size == (w, h) else f.resize((w, h))
        grid.paste(f, ((k % cols) * (w + gap), (k // cols) * (h + gap)))
    return grid


def run_mementos(ctx: Context, item: Item) -> dict:
    r = item.data
    grid = compose_grid([_image(p, r.source_line) for p in r.image_paths])
    prompt = MEMENTOS_PROMPT.format(n=len(r.image_paths))
    res, ms = _answer(ctx, grid, prompt)
    rec = {"id": item.id, "source": r.source_line, "images": [str(p) for p in r.image_paths], "prompt": prompt,
           "raw": res.answer, "label": r.description, "overlap": overlap_score(res.answer, r.description),
           "judge_reply": None, "judge_score": None, **_result_fields(res, ms)}
    if ctx.judge is not None:
        rec["judge_reply"] = ctx.judge.complete(build_judge_prompt(res.answer, r.description))
        rec["judge_score"] = parse_judge_score(rec["judge_reply"])
    return rec


NAV_PROMPT = ("You are a robot in a room. Your goal: {goal}. The image is your current camera view. Choose your "
              "next action: \"forward\" moves 0.25 m ahead, \"left\" and \"right\" turn 15 degrees, \"stay\" means "
              "you have arrived. Reply with JSON only, for example {{\"action\": \"forward\"}}.")


def make_sim(cfg: EvalConfig):
    if cfg.sim == "habitat":
        from edgevr.navsim import HabitatSim

        goals = {k: tuple(v) for k, v in json.loads(Path(cfg.goals).read_text()).items()}
        return HabitatSim(cfg.scene, goals, size=cfg.size or (320, 240))
    from edgevr.navsim import NavSim

    return NavSim(size=cfg.size or (320, 240))


def run_episode(ctx: Context, item: Item) -> dict:
    """max_steps steps, or fewer: when a step leaves the pose unchanged (stay, a blocked forward, a malformed
    reply) the next input is the same view and prompt, and greedy decoding gives the same reply for every
    remaining step, so the episode ends there and a malformed reply counts once for each step left."""
    from edgevr.navsim import SUCCESS_DISTANCE

    ep, sim, cfg = item.data, ctx.sim, ctx.cfg
    sim.reset(ep)
    prompt = NAV_PROMPT.format(goal=ep.goal_text)
    start = sim.distance_to_goal()
    steps, malformed = [], 0
    for k in range(cfg.max_steps):
        res, ms = _answer(ctx, sim.render(), prompt)
        action = parse_action(res.answer)
        moved = sim.step(action) if action is not None else False
        malformed += action is None
        steps.append({"raw": res.answer, "action": action, "moved": moved, "latency_ms": round(ms, 3)})
        if not moved:
            if action is None:
                malformed += cfg.max_steps - k - 1
            break
    final = sim.distance_to_goal()
    return {"id": item.id, "goal": ep.goal_name, "start": list(ep.start), "layout_seed": ep.layout_seed,
            "prompt": prompt, "steps": steps, "steps_run": len(steps), "max_steps": cfg.max_steps,
            "fixed_point": len(steps) < cfg.max_steps, "malformed": malformed, "start_distance": start,
            "final_distance": final, "success": final <= SUCCESS_DISTANCE}


RUNNERS = {"intentions": run_intention, "mementos": run_mementos, "navigation": run_episode}


# --- summaries ------------------------------------------------------------------------------------------------
def _mean(xs):
    xs = list(xs)
    return sum(xs) / len(xs) if xs else None


def summarize(cfg: EvalConfig, records: list[dict]) -> dict:
    good = [r for r in records if not r.get("bad")]
    s = {"task": cfg.task, "n": len(good), "bad": len(records) - len(good)}
    if cfg.task == "intentions":
        s["correct"] = sum(r["correct"] for r in good)
        s["accuracy"] = s["correct"] / len(good) if good else None
        s["unparsed"] = sum(r["parsed"] is None for r in good)
        labels = sorted({r["label"] for r in good if r.get("label")})
        if labels:
            s["per_label"] = {}
            for lab in labels:
                mine = [r for r in good if r.get("label") == lab]
                s["per_label"][lab] = {"n": len(mine), "accuracy": sum(r["correct"] for r in mine) / len(mine),
                                       "unparsed": sum(r["parsed"] is None for r in mine)}
    elif cfg.task == "mementos":
        scores = [r["judge_score"] for r in good if r["judge_score"] is not None]
        s["judge"] = judge_label(cfg)
        s["mean_judge_score"] = _mean(scores)
        s["judge_scored"] = len(scores)
        s["judge_unparsed"] = len(good) - len(scores) if cfg.judge_model or cfg.judge_url else 0
        s["mean_overlap"] = _mean(r["overlap"] for r in good)
        s["overlap_metric"] = OVERLAP_METRIC
    else:
        s["mean_final_distance"] = _mean(r["final_distance"] for r in good)
        s["mean_start_distance"] = _mean(r["start_distance"] for r in good)
        s["malformed"] = sum(r["malformed"] for r in good)
        s["steps"] = len(good) * cfg.max_steps
        s["malformed_rate"] = s["malformed"] / s["steps"] if good else None
        s["success_rate"] = _mean(float(r["success"]) for r in good)
    if cfg.task != "navigation":
        s["mean_latency_ms"] = _mean(r["latency_ms"] for r in good)
        s["pass2_skipped"] = sum(bool(r.get("skipped_pass2")) for r in good)
    else:
        s["mean_latency_ms"] = _mean(st["latency_ms"] for r in good for st in r["steps"])
    return s


# --- the runner -----------------------------------------------------------------------------------------------
def read_records(path: Path) -> dict[str, dict]:
    """id -> record; a torn last line (an interrupted write) is dropped and the file rewritten without it."""
    if not path.is_file():
        return {}
    done, torn = {}, False
    for line in path.read_text(encoding="utf-8").splitlines():
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
            done[rec["id"]] = rec
        except (ValueError, KeyError, TypeError):
            torn = True
    if torn:
        tmp = path.with_suffix(".tmp")
        tmp.write_text("".join(json.dumps(r) + "\n" for r in done.values()), encoding="utf-8")
        tmp.replace(path)
    return done


def _config_json(cfg: EvalConfig) -> dict:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items()}


def check_resume(out: Path, cfg: EvalConfig) -> None:
    path = out / "config.json"
    if not path.is_file():
        return
    old = json.loads(path.read_text())
    new = _config_json(cfg)
    diff = [k for k in new if k not in RESUMABLE and old.get(k) != new[k]]
    if diff:
        shown = ", ".join(f"{k}: {old.get(k)!r} -> {new[k]!r}" for k in diff)
        raise EdgevrError(f"--resume: {out} was run with other settings ({shown}); use another --out")


def run_eval(cfg: EvalConfig, resume: bool = False, engine=None, judge=None, json_path=None,
             progress: bool = True) -> dict:
    """Runs (or continues) one evaluation and returns its summary. engine/judge replace the loaded ones."""
    from tqdm import tqdm

    check_config(cfg)
    if cfg.backend == "onnx":
        adopt_artifact_layout(cfg)
    out = Path(cfg.out or default_out(cfg))
    cfg.out = str(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise EdgevrError(f"cannot create {out}: {e.strerror}") from None
    if resume:
        check_resume(out, cfg)
    items, skipped = load_items(cfg, out)
    if cfg.limit is not None:
        items = items[:cfg.limit]
    rec_path = out / "records.jsonl"
    done = read_records(rec_path) if resume else {}
    if not resume:
        rec_path.write_text("")
    (out / "config.json").write_text(json.dumps(_config_json(cfg), indent=2) + "\n")
    todo = [it for it in items if it.id not in done]
    if todo:
        ctx = Context(cfg, engine if engine is not None else load_engine(cfg))
        if cfg.task == "mementos":
            ctx.judge = judge if judge is not None else load_judge(cfg)
        if cfg.task == "navigation":
            ctx.sim = make_sim(cfg)
        unit = "episode" if cfg.task == "navigation" else "sample"
        bar = tqdm(todo, desc=f"{cfg.task} {cfg.mode}", unit=unit, disable=not progress or None, file=sys.stderr)
        try:
            with open(rec_path, "a", encoding="utf-8") as fh:
                for it in bar:
                    try:
                        rec = RUNNERS[cfg.task](ctx, it)
                    except BadSample as e:
                        if not cfg.skip_bad:
                            raise EdgevrError(str(e)) from None
                        rec = {"id": it.id, "bad": str(e)}
                    fh.write(json.dumps(rec, ensure_ascii=False) + "\n")
                    fh.flush()
                    done[it.id] = rec
        except KeyboardInterrupt:
            print(f"edgevr: {len(done)} records kept in {rec_path}; --resume continues", file=sys.stderr)
            raise
    records = [done[it.id] for it in items if it.id in done]
    summary = summarize(cfg, records)
    summary["skipped"] = skipped + summary.pop("bad")
    summary.update(model=cfg.model if cfg.backend == "torch" else cfg.artifact, backend=cfg.backend,
                   reasoner=None if cfg.mode == "baseline" or cfg.ablation == "duplicate_image" else (
                       cfg.reasoner if cfg.backend == "torch" else "artifact"), mode=cfg.mode,
                   tau=cfg.tau if cfg.mode == "adaptive" else None, order=cfg.order, ablation=cfg.ablation,
                   data=cfg.data, limit=cfg.limit, records=str(rec_path))
    text = json.dumps(summary, indent=2) + "\n"
    (out / "summary.json").write_text(text)
    if json_path:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(text)
    return summary


def format_summary(s: dict) -> str:
    metric = METRICS[s["task"]]
    value = s.get(metric)
    text = f"{s['task']} {s['mode']}: n={s['n']} {metric}={'n/a' if value is None else f'{value:.4f}'}"
    if s["task"] == "intentions":
        text += f" unparsed={s['unparsed']}"
    elif s["task"] == "mementos":
        text += f" mean_overlap={s['mean_overlap']:.4f} (text overlap, not the paper's metric)"
    else:
        text += f" malformed={s['malformed']}/{s['steps']} steps"
    return text + (f" skipped={s['skipped']}" if s["skipped"] else "")


# --- CLI ------------------------------------------------------------------------------------------------------
def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}") from None
    return w, h


def add_data_args(p: argparse.ArgumentParser) -> None:
    """Everything of an eval run except the model, the mode and the output."""
    from edgevr.cli import add_model_args

    add_model_args(p)
    p.add_argument("--task", required=True, choices=TASKS)
    p.add_argument("--tau", type=float, default=0.9, help="adaptive: answer from pass 1 when p(first token) > tau")
    p.add_argument("--backend", default="torch", choices=["torch", "onnx"])
    p.add_argument("--artifact", default=None, help="artifact directory for --backend onnx")
    p.add_argument("--data", default="synthetic", help="a JSONL file (episodes JSONL for navigation), or synthetic")
    p.add_argument("--data-seed", type=int, default=0, help="seed of the synthetic data / navigation episodes")
    p.add_argument("--synthetic-n", type=int, default=None,
                   help="intentions: scenes generated, the test split (10%%) is evaluated (default 1000); "
                        "mementos: sequences (default 100)")
    p.add_argument("--size", type=parse_size, default=None,
                   help="WxH of generated images: intentions 640x360, mementos frames and navigation views 320x240")
    p.add_argument("--limit", type=int, default=None, help="the first N samples only")
    p.add_argument("--skip-bad", action="store_true", help="skip and count bad rows instead of stopping")
    p.add_argument("--max-new-tokens", type=int, default=32)
    p.add_argument("--frames", default="grid", choices=["grid", "multi"], help="mementos: how frames are shown")
    p.add_argument("--judge-model", default=None, help="mementos: a preset or checkpoint run as the judge")
    p.add_argument("--judge-url", default=None,
                   help="mementos: an OpenAI-compatible server (API key from $EDGEVR_JUDGE_API_KEY)")
    p.add_argument("--judge-name", default="default", help="the model name sent to --judge-url")
    p.add_argument("--episodes", type=int, default=20, help="navigation episodes")
    p.add_argument("--max-steps", type=int, default=30, help="navigation steps per episode")
    p.add_argument("--sim", default="navsim", choices=["navsim", "habitat"])
    p.add_argument("--scene", default=None, help="--sim habitat: the scene file")
    p.add_argument("--goals", default=None, help="--sim habitat: JSON {goal name: [x, y]} in navsim's floor frame")
    p.add_argument("--resume", action="store_true", help="continue the records in --out")


def config_from_args(args, **override) -> EvalConfig:
    names = {f.name for f in fields(EvalConfig)}
    values = {k: v for k, v in vars(args).items() if k in names}
    values.update(override)
    return EvalConfig(**values)


def cmd_eval(args) -> int:
    cfg = config_from_args(args, out=args.out or "")
    s = run_eval(cfg, resume=args.resume, json_path=args.json)
    print(format_summary(s))
    print(f"records: {s['records']}")
    return 0


def add_parser(subparsers) -> None:
    from edgevr import report

    p = subparsers.add_parser("eval", help="run a robotics task: intentions, mementos or navigation")
    add_data_args(p)
    p.add_argument("--mode", default="loop", choices=["baseline", "naive", "loop", "adaptive"])
    p.add_argument("--out", default=None, help="run directory (default runs/TASK/MODEL-MODE...)")
    p.add_argument("--json", default=None, help="also write the summary to this file")
    p.set_defaults(func=cmd_eval)
    report.add_parsers(subparsers, add_data_args)
