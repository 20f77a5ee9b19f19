"""`edgevr eval`: the three tasks end to end on tiny presets, scoring through scripted engines, bad data,
interrupted and resumed runs, the judges."""

import json
import math

import pytest
from PIL import Image
from test_judge import _Server

from edgevr.constants import TASKS
from edgevr.eval import EvalConfig, run_eval, synthetic_intentions
from edgevr.eval.runner import REGISTRY
from edgevr.judge import LocalJudge, overlap_score
from edgevr.loop import Result
from edgevr.navsim import NavSim, make_episodes
from edgevr.synth import write_dataset

SMALL = ["--max-new-tokens", "4"]
INTENTIONS = ["eval", "--task", "intentions", "--model", "tiny-qwen2.5-vl", "--synthetic-n", "40", "--size", "64x36"]
MEMENTOS = ["eval", "--task", "mementos", "--model", "tiny-qwen2.5-vl", "--synthetic-n", "2", "--size", "48x36"]
NAVIGATION = ["eval", "--task", "navigation", "--model", "tiny-qwen2.5-vl", "--episodes", "2", "--max-steps", "3",
              "--size", "32x24"]


@pytest.fixture
def cli():
    import edgevr.cli

    return edgevr.cli.main


class Scripted:
    """An engine whose reply is reply(prompt, call index); it records what it was shown."""

    def __init__(self, reply):
        self.reply, self.calls, self.constraints = reply, [], []

    def answer(self, image, prompt, mode="loop", tau=0.9, max_new_tokens=32, constraint=None):
        self.calls.append((image, prompt, mode))
        self.constraints.append(constraint)
        return Result([], self.reply(prompt, len(self.calls) - 1), mode, skipped_pass2=mode == "baseline")


def records(run_dir):
    return [json.loads(line) for line in (run_dir / "records.jsonl").read_text().splitlines()]


def write_jsonl(path, rows):
    path.write_text("".join((r if isinstance(r, str) else json.dumps(r)) + "\n" for r in rows))
    return path


def test_every_task_is_registered_and_reports_its_headline_metric(tmp_path):
    from edgevr.constants import TASK_METRICS

    assert tuple(REGISTRY) == TASKS
    cfg = EvalConfig("navigation", model="tiny-qwen2.5-vl", episodes=1, max_steps=1, size=(32, 24), out=str(tmp_path))
    s = run_eval(cfg, engine=Scripted(lambda p, i: '{"action": "stay"}'), progress=False)
    assert s[TASK_METRICS["navigation"]] == s["mean_final_distance"]


# --- intentions --------------------------------------------------------------------------------------------
def test_intentions_end_to_end(cli, tiny_name, tmp_path):
    out, js = tmp_path / "run", tmp_path / "summary.json"
    assert cli(INTENTIONS + SMALL + ["--model", tiny_name, "--limit", "3", "--out", str(out), "--json", str(js)]) == 0
    s = json.loads(js.read_text())
    recs = records(out)
    assert s["task"] == "intentions" and s["n"] == 3 == len(recs) and s["model"] == tiny_name
    assert s["accuracy"] == sum(r["correct"] for r in recs) / 3
    assert s["unparsed"] == sum(r["parsed"] is None for r in recs)
    assert sum(v["n"] for v in s["per_label"].values()) == 3
    for r in recs:
        assert {"prompt", "raw", "parsed", "correct", "answer", "label"} <= set(r)
        assert "A) " in r["prompt"] and "D) " in r["prompt"] and r["label"] in s["per_label"]
        assert r["correct"] == (r["parsed"] == r["answer"])
    assert json.loads((out / "summary.json").read_text()) == s


def test_letter_choice_answers_every_item_with_one_option_letter(cli, tmp_path):
    """--letter-choice: a random model's answers are each exactly one of A-D, all of them parsed."""
    pytest.importorskip("llguidance")
    out, js = tmp_path / "run", tmp_path / "summary.json"
    assert cli(INTENTIONS + SMALL + ["--model", "tiny-qwen2.5-vl", "--limit", "4", "--letter-choice", "--out",
                                     str(out), "--json", str(js)]) == 0
    s, recs = json.loads(js.read_text()), records(out)
    assert s["letter_choice"] and s["unparsed"] == 0 and len(recs) == 4
    assert all(r["raw"] in ("A", "B", "C", "D") and r["parsed_letter"] == r["raw"] for r in recs)


def test_synthetic_intentions_are_the_generators_test_split(tmp_path):
    write_dataset(tmp_path / "full", 30, seed=3, size=(64, 36))
    path = synthetic_intentions(tmp_path / "eval", 30, 3, (64, 36))
    assert path.read_text() == (tmp_path / "full" / "test.jsonl").read_text()
    for row in map(json.loads, path.read_text().splitlines()):
        assert (tmp_path / "eval" / row["image"]).read_bytes() == (tmp_path / "full" / row["image"]).read_bytes()


def test_intention_scoring_and_per_behaviour_breakdown(tmp_path):
    cfg = EvalConfig("intentions", model="tiny-qwen2.5-vl", synthetic_n=50, size=(64, 36), out=str(tmp_path / "b"))
    s = run_eval(cfg, engine=Scripted(lambda p, i: "I think the answer is B."), progress=False)
    recs = records(tmp_path / "b")
    assert s["n"] == 5 and s["unparsed"] == 0
    assert s["accuracy"] == sum(r["answer"] == 1 for r in recs) / 5
    for label, v in s["per_label"].items():
        mine = [r for r in recs if r["label"] == label]
        assert v == {"n": len(mine), "accuracy": sum(r["answer"] == 1 for r in mine) / len(mine), "unparsed": 0}

    def oracle(prompt, i):  # replies with the text of the option the records say is right
        row = next(r for r in recs if r["prompt"] == prompt)
        return prompt.splitlines()[1 + row["answer"]][3:]

    s = run_eval(EvalConfig("intentions", model="tiny-qwen2.5-vl", synthetic_n=50, size=(64, 36), out=str(tmp_path / "o")),
                 engine=Scripted(oracle), progress=False)
    assert s["accuracy"] == 1.0 and s["unparsed"] == 0
    s = run_eval(EvalConfig("intentions", model="tiny-qwen2.5-vl", synthetic_n=50, size=(64, 36), out=str(tmp_path / "u")),
                 engine=Scripted(lambda p, i: "hard to say"), progress=False)
    assert s["accuracy"] == 0.0 and s["unparsed"] == 5


# --- bad data ------------------------------------------------------------------------------------------------
def _intentions_file(tmp_path, bad: dict | None):
    Image.new("RGB", (16, 12), (90, 90, 90)).save(tmp_path / "ok.png")
    good = {"image": "ok.png", "question": "What is the person doing?", "options": ["a", "b", "c", "d"],
            "answer": 2}
    return write_jsonl(tmp_path / "data.jsonl", [good, dict(good, **bad) if bad else good, good])


@pytest.mark.parametrize("bad, problem", [
    ({"image": "missing.png"}, "image not found"),
    ({"options": ["a", "b", "c"]}, "expected 4 options, got 3"),
    ({"answer": 4}, "answer 4 out of range"),
])
def test_bad_rows_name_file_and_line_or_are_skipped_and_counted(cli, tmp_path, capsys, bad, problem):
    data = _intentions_file(tmp_path, bad)
    base = ["eval", "--task", "intentions", "--model", "tiny-qwen2.5-vl", "--data", str(data), "--out",
            str(tmp_path / "r")] + SMALL
    assert cli(base) == 2
    err = capsys.readouterr().err
    assert err.startswith("edgevr: error: ") and f"{data}:2" in err and problem in err
    assert cli(base + ["--skip-bad", "--json", str(tmp_path / "s.json")]) == 0
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["n"] == 2 and s["skipped"] == 1


def test_an_image_that_does_not_decode_is_a_bad_sample(cli, tmp_path, capsys):
    data = _intentions_file(tmp_path, {"image": "broken.png"})
    (tmp_path / "broken.png").write_bytes(b"not a png at all")
    base = ["eval", "--task", "intentions", "--model", "tiny-qwen2.5-vl", "--data", str(data), "--out",
            str(tmp_path / "r")] + SMALL
    assert cli(base) == 2
    assert f"{data}:2" in capsys.readouterr().err
    assert cli(base + ["--skip-bad", "--json", str(tmp_path / "s.json")]) == 0
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["n"] == 2 and s["skipped"] == 1


def test_an_empty_file_is_an_error_even_when_skipping(cli, tmp_path, capsys):
    (tmp_path / "empty.jsonl").write_text("\n")
    for task in ("intentions", "mementos"):
        argv = ["eval", "--task", task, "--data", str(tmp_path / "empty.jsonl"), "--out", str(tmp_path / task)]
        assert cli(argv + ["--skip-bad"]) == 2
        assert f"{tmp_path / 'empty.jsonl'}: file is empty" in capsys.readouterr().err


def test_mementos_missing_frame_names_the_line(cli, tmp_path, capsys):
    Image.new("RGB", (16, 12)).save(tmp_path / "f0.png")
    data = write_jsonl(tmp_path / "m.jsonl", [{"images": ["f0.png", "f1.png"], "description": "a robot turns"}])
    assert cli(["eval", "--task", "mementos", "--data", str(data), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert f"{data}:1" in err and "f1.png" in err


# --- resume --------------------------------------------------------------------------------------------------
def test_resume_continues_without_duplicates(cli, tmp_path, capsys):
    out = tmp_path / "run"
    base = INTENTIONS + SMALL + ["--mode", "baseline", "--out", str(out)]
    assert cli(base + ["--limit", "2"]) == 0
    first = (out / "records.jsonl").read_text().splitlines()
    assert cli(base + ["--limit", "4", "--resume", "--json", str(tmp_path / "s.json")]) == 0
    lines = (out / "records.jsonl").read_text().splitlines()
    assert lines[:2] == first and len(lines) == 4
    assert len({json.loads(x)["id"] for x in lines}) == 4
    assert json.loads((tmp_path / "s.json").read_text())["n"] == 4
    # other settings cannot resume into the same directory; without --resume the records start afresh
    assert cli(base + ["--mode", "loop", "--resume"]) == 2
    err = capsys.readouterr().err
    assert "--resume" in err and "mode: 'baseline' -> 'loop'" in err
    assert cli(base + ["--limit", "1"]) == 0
    assert len(records(out)) == 1


def test_ctrl_c_keeps_the_records_and_resume_runs_only_the_rest(tmp_path):
    cfg = EvalConfig("intentions", model="tiny-qwen2.5-vl", synthetic_n=50, size=(64, 36), out=str(tmp_path / "run"))

    def interrupted(prompt, i):
        if i == 2:
            raise KeyboardInterrupt
        return "A"

    with pytest.raises(KeyboardInterrupt):
        run_eval(cfg, engine=Scripted(interrupted), progress=False)
    assert [r["id"] for r in records(tmp_path / "run")] == ["line 1", "line 2"]
    with open(tmp_path / "run" / "records.jsonl", "a") as fh:
        fh.write('{"id": "line 3", "raw": "tor')  # a write cut short
    rest = Scripted(lambda p, i: "A")
    s = run_eval(cfg, resume=True, engine=rest, progress=False)
    assert len(rest.calls) == 3 and s["n"] == 5
    assert [r["id"] for r in records(tmp_path / "run")] == [f"line {k}" for k in range(1, 6)]


# --- mementos ------------------------------------------------------------------------------------------------
def test_mementos_end_to_end_with_a_local_judge(cli, tmp_path):
    out, js = tmp_path / "run", tmp_path / "s.json"
    argv = MEMENTOS + SMALL + ["--judge-model", "tiny-gemma3", "--out", str(out), "--json", str(js)]
    assert cli(argv) == 0
    s, recs = json.loads(js.read_text()), records(out)
    assert s["task"] == "mementos" and s["n"] == 2 == len(recs) and s["judge"] == "local:tiny-gemma3"
    # a random tiny judge rarely says "Score: N": every sample is either scored or counted as unparsed
    scored = [r["judge_score"] for r in recs if r["judge_score"] is not None]
    assert s["judge_scored"] == len(scored) and s["judge_unparsed"] == 2 - len(scored)
    assert s["mean_judge_score"] == (sum(scored) / len(scored) if scored else None)
    assert all(isinstance(r["judge_reply"], str) for r in recs)
    assert s["mean_overlap"] == pytest.approx(sum(overlap_score(r["raw"], r["label"]) for r in recs) / 2)
    assert "not the paper's metric" in s["overlap_metric"]
    rows = [json.loads(x) for x in (out / "data" / "mementos.jsonl").read_text().splitlines()]
    assert len(rows) == 2 and all(len(r["images"]) == 4 and r["description"].startswith("The robot") for r in rows)
    assert "4 frames" in recs[0]["prompt"]


def test_local_judge_scores_are_parsed_and_counted(tmp_path):
    judge_engine = Scripted(lambda p, i: ["Score: 5", "no idea", "I'd rate this 3/5"][i])
    cfg = EvalConfig("mementos", model="tiny-qwen2.5-vl", synthetic_n=3, size=(48, 36), judge_model="some-judge", out=str(tmp_path / "r"))
    s = run_eval(cfg, engine=Scripted(lambda p, i: "The robot turns left."),
                 judge=LocalJudge(judge_engine), progress=False)
    assert s["judge_scored"] == 2 and s["judge_unparsed"] == 1 and s["mean_judge_score"] == 4.0
    image, prompt, mode = judge_engine.calls[0]
    assert mode == "baseline" and image.size == (56, 56) and image.getextrema() == ((128, 128),) * 3
    assert "The robot turns left." in prompt and "Score: N" in prompt
    assert [r["judge_score"] for r in records(tmp_path / "r")] == [5, None, 3]


def test_mementos_with_an_http_judge(cli, tmp_path):
    with _Server("Score: 3") as server:
        argv = MEMENTOS + SMALL + ["--judge-url", server.url, "--judge-name", "j", "--out", str(tmp_path / "r"),
                                   "--json", str(tmp_path / "s.json")]
        assert cli(argv) == 0
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["mean_judge_score"] == 3.0 and s["judge_scored"] == 2 and len(server.requests) == 2
    assert server.requests[0]["body"]["model"] == "j"


def test_mementos_without_judge_reports_overlap_only(tmp_path):
    s = run_eval(EvalConfig("mementos", model="tiny-qwen2.5-vl", synthetic_n=1, size=(48, 36), out=str(tmp_path / "r")),
                 engine=Scripted(lambda p, i: "The robot starts in a room."), progress=False)
    assert s["mean_judge_score"] is None and s["judge"] is None and s["judge_unparsed"] == 0
    assert 0.0 < s["mean_overlap"] < 1.0


def test_mementos_frames_multi_feeds_each_items_frames_as_one_k_image_prompt(cli, tmp_path):
    from edgevr.datasets import load_image
    from edgevr.eval.mementos import MULTI_PROMPT, subsample
    from edgevr.runtime import Engine

    out = tmp_path / "r"
    assert cli(MEMENTOS + ["--frames", "multi", "--max-frames", "3", "--max-new-tokens", "4", "--out", str(out)]) == 0
    recs = records(out)
    assert len(recs) == 2
    eng = Engine.load("tiny-qwen2.5-vl")
    for rec in recs:
        paths = subsample(rec["images"], 3)
        assert len(paths) == min(3, len(rec["images"])) and rec["prompt"] == MULTI_PROMPT.format(n=len(paths))
        assert rec["raw"] == eng.answer([load_image(p) for p in paths], rec["prompt"], max_new_tokens=4).answer


def test_subsample_keeps_first_and_last_evenly():
    from edgevr.eval.mementos import subsample

    assert subsample(list(range(10)), 4) == [0, 3, 6, 9] and subsample([1, 2], 5) == [1, 2]
    assert subsample(list(range(7)), 1) == [6] and subsample(list(range(7)), None) == list(range(7))


def test_unsupported_choices_are_clear_errors(cli, tmp_path, capsys):
    assert cli(MEMENTOS + ["--max-frames", "2", "--out", str(tmp_path / "a")]) == 2
    assert "--frames multi" in capsys.readouterr().err
    assert cli(MEMENTOS + ["--judge-model", "tiny-gemma3", "--judge-url", "http://x", "--out", str(tmp_path)]) == 2
    assert "one judge" in capsys.readouterr().err
    assert cli(INTENTIONS + ["--backend", "onnx", "--out", str(tmp_path / "b")]) == 2
    assert "--artifact" in capsys.readouterr().err


# --- navigation ----------------------------------------------------------------------------------------------
def test_navigation_end_to_end(cli, tmp_path):
    out, js = tmp_path / "run", tmp_path / "s.json"
    assert cli(NAVIGATION + ["--max-new-tokens", "8", "--out", str(out), "--json", str(js)]) == 0
    s, recs = json.loads(js.read_text()), records(out)
    assert s["task"] == "navigation" and s["n"] == 2 == len(recs) and s["steps"] == 6
    assert s["mean_final_distance"] == pytest.approx(sum(r["final_distance"] for r in recs) / 2)
    assert s["malformed"] == sum(r["malformed"] for r in recs) and 0 <= s["malformed"] <= 6
    for r in recs:
        assert 1 <= r["steps_run"] <= 3 and '{"action": "forward"}' in r["prompt"]
        assert all({"raw", "action", "moved"} <= set(st) for st in r["steps"])


def test_the_navigation_prompt_states_the_simulators_step_sizes():
    from edgevr.eval.navigation import PROMPT
    from edgevr.navsim import STEP_M, TURN_DEG

    assert f"moves {STEP_M:g} m ahead" in PROMPT and f"turn {TURN_DEG:g} degrees" in PROMPT


def _nav(tmp_path, reply, name, max_steps=4):
    cfg = EvalConfig("navigation", model="tiny-qwen2.5-vl", episodes=2, max_steps=max_steps, size=(32, 24), out=str(tmp_path / name))
    engine = Scripted(reply)
    return run_eval(cfg, engine=engine, progress=False), records(tmp_path / name), engine


def test_navigation_turns_move_nothing_and_are_not_malformed(tmp_path):
    s, recs, engine = _nav(tmp_path, lambda p, i: 'Sure: {"action": "left"}', "left")
    assert s["malformed"] == 0 and len(engine.calls) == 8
    assert all(r["final_distance"] == pytest.approx(r["start_distance"]) for r in recs)
    assert "go to the" in engine.calls[0][1] and engine.calls[0][0].size == (32, 24)


def test_navigation_replies_are_constrained_to_the_action_schema_unless_free_text(tmp_path):
    _, _, engine = _nav(tmp_path, lambda p, i: '{"action": "left"}', "schema", max_steps=1)
    schema = engine.constraints[0].schema
    assert schema["properties"]["action"]["enum"] == ["stay", "forward", "left", "right"]
    assert all(c == engine.constraints[0] for c in engine.constraints)
    cfg = EvalConfig("navigation", model="tiny-qwen2.5-vl", episodes=1, max_steps=1, size=(32, 24), free_text=True,
                     out=str(tmp_path / "free"))
    free = Scripted(lambda p, i: '{"action": "left"}')
    s = run_eval(cfg, engine=free, progress=False)
    assert free.constraints == [None] and s["constrained"] is False


def test_navigation_on_a_random_model_is_never_malformed_when_constrained(cli, tmp_path):
    js = tmp_path / "s.json"
    assert cli(NAVIGATION + ["--out", str(tmp_path / "run"), "--json", str(js)]) == 0
    s = json.loads(js.read_text())
    assert s["constrained"] and s["malformed"] == 0 and s["steps"] == 6


def test_malformed_replies_skip_the_step_and_count_for_every_step_left(tmp_path):
    s, recs, engine = _nav(tmp_path, lambda p, i: "I would go left", "bad")
    # nothing moves, so the view and the prompt repeat and greedy decoding repeats the reply: one call each
    assert len(engine.calls) == 2 and s["malformed"] == 8 == s["steps"] and s["malformed_rate"] == 1.0
    assert all(r["fixed_point"] and r["final_distance"] == r["start_distance"] for r in recs)


def test_forward_replies_follow_the_simulator(tmp_path):
    s, recs, _ = _nav(tmp_path, lambda p, i: '{"action": "forward"}', "fwd", max_steps=5)
    sim = NavSim(size=(32, 24))
    for ep, r in zip(make_episodes(2, 0), recs):
        sim.reset(ep)
        for _ in range(5):
            if not sim.step("forward"):
                break
        assert r["final_distance"] == pytest.approx(sim.distance_to_goal())
        moved = sum(st["moved"] for st in r["steps"])
        x, y = ep.start[0] + 0.25 * moved * math.cos(math.radians(ep.start[2])), ep.start[1] + 0.25 * moved * \
            math.sin(math.radians(ep.start[2]))
        assert sim.pose[:2] == pytest.approx((x, y))
    assert s["malformed"] == 0 and s["mean_final_distance"] == pytest.approx(sum(r["final_distance"] for r in recs) / 2)


def test_navigation_episodes_from_a_file(cli, tmp_path, capsys):
    ep = make_episodes(1, 5)[0]
    row = {"goal": ep.goal_name, "start": list(ep.start), "layout_seed": ep.layout_seed}
    data = write_jsonl(tmp_path / "eps.jsonl", [row, dict(row, goal_text="find the ball")])
    cfg = EvalConfig("navigation", model="tiny-qwen2.5-vl", data=str(data), max_steps=2, size=(32, 24), out=str(tmp_path / "r"))
    engine = Scripted(lambda p, i: '{"action": "right"}')
    s = run_eval(cfg, engine=engine, progress=False)
    assert s["n"] == 2 and [r["id"] for r in records(tmp_path / "r")] == ["line 1", "line 2"]
    assert "go to the" in engine.calls[0][1] and "find the ball" in engine.calls[-1][1]
    write_jsonl(data, [row, {"goal": "red ball", "start": [1.0, 2.0]}])
    assert cli(NAVIGATION + ["--data", str(data), "--out", str(tmp_path / "b")]) == 2
    assert f"{data}:2: bad episode" in capsys.readouterr().err


def test_onnx_backend_gives_the_torch_backends_records(cli, tmp_path):
    from edgevr.export import ExportConfig, export_artifact

    export_artifact(ExportConfig(out=str(tmp_path / "art"), order="prompt_first"), progress=False)
    base = INTENTIONS + ["--max-new-tokens", "6", "--limit", "2"]
    assert cli(base + ["--order", "prompt_first", "--out", str(tmp_path / "torch")]) == 0
    assert cli(base + ["--backend", "onnx", "--artifact", str(tmp_path / "art"), "--out", str(tmp_path / "onnx")]) == 0
    torch_recs, onnx_recs = records(tmp_path / "torch"), records(tmp_path / "onnx")
    assert [r["raw"] for r in onnx_recs] == [r["raw"] for r in torch_recs]
    assert [r["first_token_prob"] for r in onnx_recs] == pytest.approx([r["first_token_prob"] for r in torch_recs])
    s = json.loads((tmp_path / "onnx" / "summary.json").read_text())
    assert s["backend"] == "onnx" and s["order"] == "prompt_first" and s["reasoner"] == "artifact"
    onnx = base + ["--backend", "onnx", "--artifact", str(tmp_path / "art"), "--out", str(tmp_path / "x")]
    assert cli(onnx + ["--ablation", "no_original"]) == 2  # the artifact's layout is fixed at export
