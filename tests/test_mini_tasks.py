"""The other two tasks in miniature (issue 27 item 7): the navigation and sequence training rows
(training/mini/tasks.py) are what the evals send, the navigation expert (edgevr.navsim.Expert) reaches its goals,
no evaluation seed is trained on, the continuation (training/mini/tasks_continue.py) trains and saves a loadable
model, and the rule judge (edgevr.judge.RuleJudge) scores synth_seq's descriptions by their events' order."""

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from edgevr.answers import parse_action, parse_judge_score
from edgevr.errors import EdgevrError
from edgevr.eval import EvalConfig, run_eval
from edgevr.judge import RuleJudge
from edgevr.result import Result

ROOT = Path(__file__).resolve().parents[1]
SMALL = (48, 36)


def load(name: str):
    if name not in sys.modules:
        sys.path.insert(0, str(ROOT / "training" / "mini"))
        spec = importlib.util.spec_from_file_location(name, ROOT / "training" / "mini" / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name]


class Replay:
    """An engine that replies with the given answers in order and records what it was shown."""

    def __init__(self, answers):
        self.answers, self.calls = list(answers), []

    def answer(self, image, prompt, mode="loop", tau=0.9, max_new_tokens=32, constraint=None):
        self.calls.append((image, prompt, constraint))
        return Result([], self.answers[len(self.calls) - 1], mode, skipped_pass2=mode == "baseline")


def rows_of(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines()]


def pixels(im) -> np.ndarray:
    return np.asarray(im.convert("RGB"))


@pytest.mark.parametrize("history", [1, 2])
def test_navigation_rows_are_what_the_eval_sends_and_the_expert_reaches_every_goal(tmp_path, history):
    tasks = load("tasks")
    stats = tasks.navigation_rows(tmp_path, "train", 4, tasks.TRAIN_SEED, SMALL, history)
    rows = rows_of(tmp_path / "nav_train.jsonl")
    assert stats["dropped"] == [] and stats["rows"] == len(rows) and stats["actions"]["stay"] >= 4
    # the navigation eval on the same episodes, the rows' answers as the replies: it shows the rows' views and
    # prompts, and the expert's actions bring every episode to its goal in the eval's own simulator
    eng = Replay([r["answer"] for r in rows])
    cfg = EvalConfig("navigation", model="tiny-qwen2.5-vl", episodes=4, max_steps=100, size=SMALL, history=history,
                     data_seed=tasks.TRAIN_SEED, out=str(tmp_path / "eval"))
    s = run_eval(cfg, engine=eng, progress=False)
    assert len(eng.calls) == len(rows) and s["malformed"] == 0 and s["success_rate"] == 1.0
    assert max(len(c[0]) if isinstance(c[0], list) else 1 for c in eng.calls) == history
    for (image, prompt, _), r in zip(eng.calls, rows):
        paths = [r["image"]] if "image" in r else r["images"]
        shown = image if isinstance(image, list) else [image]
        assert prompt == r["question"] and len(shown) == len(paths) <= history
        assert all(np.array_equal(pixels(a), pixels(Image.open(tmp_path / p))) for a, p in zip(shown, paths))
    recs = [json.loads(x) for x in (tmp_path / "eval" / "records.jsonl").read_text().splitlines()]
    assert [r["id"] for r in recs] == sorted({r["episode"] for r in rows}, key=[r["episode"] for r in rows].index)
    assert all(r["final_distance"] <= 0.7 and r["steps"][-1]["action"] == "stay" for r in recs)
    assert {r["answer"] for r in rows} <= {'{"action": "%s"}' % a for a in ("forward", "left", "right", "stay")}
    assert all(parse_action(r["answer"]) == r["action"] for r in rows)


def test_the_action_json_is_what_the_evals_constraint_decodes():
    """Every answer is a token path the navigation eval's constraint (its action schema, json.dumps layout) lets
    the shipped model's tokenizer write, ending where end-of-sequence is allowed."""
    from transformers import AutoTokenizer

    from edgevr.constants import ACTIONS
    from edgevr.constraint import Constraint, Guide, action_schema, tokenizer

    tasks = load("tasks")
    model = ROOT / "edgevr" / "models" / "mini-social"
    hf = AutoTokenizer.from_pretrained(str(model))
    eos = hf.convert_tokens_to_ids("<|im_end|>")
    tok = tokenizer(str(model / "tokenizer.json"), [eos])
    for action in ACTIONS:
        guide = Guide([Constraint.json_schema(action_schema(ACTIONS))], tok)
        for t in hf.encode(tasks.action_json(action), add_special_tokens=False):
            assert guide.allowed(len(hf))[0, t]
            guide.advance(0, t)
        assert guide.allowed(len(hf))[0, eos]


def test_sequence_rows_are_the_mementos_evals_grid_prompt_and_reference(tmp_path):
    tasks = load("tasks")
    tasks.sequence_rows(tmp_path, "train", 4, tasks.TRAIN_SEED, SMALL)
    rows = rows_of(tmp_path / "seq_train.jsonl")
    eng = Replay([r["answer"] for r in rows])
    cfg = EvalConfig("mementos", model="tiny-qwen2.5-vl", data="synthetic-order", synthetic_n=4, size=SMALL,
                     data_seed=tasks.TRAIN_SEED, judge_model="rules", out=str(tmp_path / "eval"))
    s = run_eval(cfg, engine=eng, progress=False)
    assert len(eng.calls) == 4
    for (image, prompt, _), r in zip(eng.calls, rows):
        assert prompt == r["question"] and np.array_equal(pixels(image), pixels(Image.open(tmp_path / r["image"])))
    recs = [json.loads(x) for x in (tmp_path / "eval" / "records.jsonl").read_text().splitlines()]
    assert [x["label"] for x in recs] == [r["answer"] for r in rows]
    assert s["mean_judge_score"] == 5.0 and s["judge_scored"] == 4 and s["mean_overlap"] == 1.0  # the references
    assert "not an LLM judge" in s["judge"]


def test_no_evaluation_seed_or_episode_is_trained_on(tmp_path):
    from edgevr.navsim import make_episodes
    from edgevr.synth_seq import make_sequence

    tasks = load("tasks")
    for seed in (0, 1, tasks.TRAIN_SEED - 1):  # the evals' --data-seed range
        with pytest.raises(EdgevrError, match="never trained on"):
            tasks.sequence_rows(tmp_path, "x", 1, seed, SMALL)
        with pytest.raises(EdgevrError, match="never trained on"):
            tasks.navigation_rows(tmp_path, "x", 1, seed, SMALL)
    sizes = tasks.make_task_data(tmp_path / "d", episodes=3, sequences=4, val=2, seed=0, size=SMALL)
    assert sizes["nav_train"]["seed"] == tasks.TRAIN_SEED and sizes["nav_val"]["seed"] == tasks.VAL_SEED
    nav = rows_of(tmp_path / "d" / "nav_train.jsonl") + rows_of(tmp_path / "d" / "nav_val.jsonl")
    evaluated = [e for s in range(10) for e in make_episodes(40, s)]  # bench_mini_tasks and eval default: seed 0
    assert not {r["layout_seed"] for r in nav} & {e.layout_seed for e in evaluated}
    assert not {r["episode"] for r in nav} & {e.id for e in evaluated}
    seq = rows_of(tmp_path / "d" / "seq_train.jsonl") + rows_of(tmp_path / "d" / "seq_val.jsonl")
    assert all(r["sequence"].startswith(("q1000_", "q2000_")) for r in seq)
    eval_grids = [pixels(load("tasks").sequence_row(make_sequence(i, 0, SMALL))[0]) for i in range(4)]
    assert not any(np.array_equal(pixels(Image.open(tmp_path / "d" / r["image"])), g) for r in seq
                   for g in eval_grids)


def test_the_tasks_continuation_trains_two_steps_and_saves_a_loadable_model(tmp_path):
    from edgevr.backbones import load_backbone

    recipe = load("train")
    data = tmp_path / "data"
    recipe.make_data(data, recipe.BUDGETS["tiny"], 0)
    mod = load("tasks_continue")
    out = tmp_path / "tc"
    assert mod.main(["--model", "tiny-qwen2.5-vl", "--data", str(data), "--out", str(out), "--steps", "2",
                     "--batch", "6", "--episodes", "1", "--sequences", "4", "--val", "1", "--share", "0.5"]) == 0
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in rows] == [1, 2] and all(np.isfinite(x["loss"]) for x in rows)
    assert sum(x[k] for x in rows for k in mod.POOLS) == 12
    res = json.loads((out / "result.json").read_text())
    assert set(res["val_loss_plain"]["before"]) == set(res["val_loss_plain"]["after"]) == {
        "navigation", "sequences", "intentions"}
    assert res["val_loss_plain"]["before"] != res["val_loss_plain"]["after"]
    assert res["rows"]["nav"] > 0 and res["rows"]["seq"] == 4 and res["rows"]["mcq"] > 0
    assert res["settings"]["steps"] == 2 and "processor" in res["machine"] and res["walls"]["train_s"] > 0
    bb = load_backbone(str(out / "model"))  # a checkpoint directory the engines load
    assert bb.llm_width == load_backbone("tiny-qwen2.5-vl").llm_width
    # the same seed draws the same rows: another run's first step has the same pools and the same loss
    again = tmp_path / "tc2"
    assert mod.main(["--model", "tiny-qwen2.5-vl", "--data", str(data), "--out", str(again), "--steps", "1",
                     "--batch", "6", "--episodes", "1", "--sequences", "4", "--val", "1", "--share", "0.5"]) == 0
    first = json.loads((again / "metrics.jsonl").read_text().splitlines()[0])
    assert {k: first[k] for k in (*mod.POOLS, "loss")} == {k: rows[0][k] for k in (*mod.POOLS, "loss")}


def test_the_rule_judge_scores_synth_seq_descriptions_by_their_events_order():
    from edgevr.synth_seq import make_sequence

    judge = RuleJudge()
    refs = [make_sequence(i, 0, (32, 24)).description for i in range(4)]  # the four scripts
    approach_wave, wave_approach, wave_leave, leave_wave = refs
    assert all(judge.score(r, r) == 5 for r in refs)
    assert judge.score(wave_approach, approach_wave) == 2  # both phases, the wrong order
    assert judge.score(wave_leave, approach_wave) == 1  # approach_wave's frames reversed: wrong events and end
    assert judge.score("A person waves at the robot.", approach_wave) == 3  # one phase right, nothing wrong
    assert judge.score("A person walks up to the robot, then waves at the robot. At the end the person is far from "
                       "the robot.", approach_wave) == 4  # the right phases, the wrong end
    for junk in ("", "zq blorp", "The robot stands still in a room."):
        assert judge.score(junk, approach_wave) == 1
    # the synonyms it lists, no more: "approaches ... and then waves" is approach, then wave
    assert judge.score("Someone approaches the robot and then waves.", approach_wave) == 5
    assert judge.score("A dog runs.", "A cat sleeps.") is None  # not a synth_seq reference: no score
    for r in refs:
        for p in refs:
            assert parse_judge_score(judge.reply(p, r)) == judge.score(p, r)


def test_the_expert_reaches_the_goal_of_every_episode_moving_only_where_the_room_is_free():
    from edgevr.navsim import SUCCESS_DISTANCE, Expert, NavSim, make_episodes

    sim, lengths = NavSim(size=(8, 8)), []
    for ep in make_episodes(30, 0) + make_episodes(30, 1000):
        sim.reset(ep)
        expert = Expert(sim.room, ep.goal_name)
        for k in range(80):
            action = expert.act(*sim.pose)
            if action == "stay":
                break
            assert sim.step(action)  # never a blocked forward
        assert action == "stay" and sim.distance_to_goal() <= 0.7 < SUCCESS_DISTANCE
        lengths.append(k)
    assert max(lengths) < 60 and sum(lengths) / len(lengths) < 30
