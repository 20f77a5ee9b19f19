import math
import sys

import numpy as np
import pytest

from edgevr.errors import EdgevrError
from edgevr.navsim import (GOALS, STEP_M, Episode, HabitatSim, NavSim, Room, blue_chair, green_plant, make_episodes,
                           make_room, red_ball)

SIZE = (80, 60)


def empty_room_sim(*things, start=(3.0, 3.0, 0.0), goal="red ball"):
    room = Room(things=list(things) or [red_ball(5.5, 5.5)])
    sim = NavSim(size=SIZE, room=room)
    sim.reset(Episode(goal, GOALS[goal], start))
    return sim


def red_pixels(img) -> int:
    a = np.asarray(img).astype(int)
    return int(((a[..., 0] > 150) & (a[..., 1] < 80) & (a[..., 2] < 80)).sum())


def test_forward_moves_exactly_one_step_along_yaw():
    sim = empty_room_sim(start=(3.0, 3.0, 0.0))
    assert sim.step("forward")
    assert sim.pose == pytest.approx((3.0 + STEP_M, 3.0, 0.0), abs=1e-12)
    assert STEP_M == 0.25
    sim = empty_room_sim(start=(3.0, 3.0, 90.0))
    sim.step("forward")
    assert (sim.x, sim.y) == pytest.approx((3.0, 3.25), abs=1e-12)


def test_turns_are_15_degrees_and_left_is_counter_clockwise():
    sim = empty_room_sim(start=(3.0, 3.0, 0.0))
    sim.step("left")
    assert sim.yaw_deg == pytest.approx(15.0)
    sim.step("forward")  # 15 degrees counter-clockwise from +x: y grows
    assert sim.y > 3.0 and sim.x == pytest.approx(3.0 + 0.25 * math.cos(math.radians(15)))
    sim.step("right")
    sim.step("right")
    assert sim.yaw_deg == pytest.approx(345.0)


def test_24_lefts_make_a_full_circle_and_stay_does_nothing():
    sim = empty_room_sim(start=(2.0, 2.5, 30.0))
    for _ in range(24):
        sim.step("left")
    assert sim.yaw_deg == pytest.approx(30.0, abs=1e-9)
    assert not sim.step("stay")
    assert sim.pose == pytest.approx((2.0, 2.5, 30.0))


def test_forward_is_blocked_by_walls():
    sim = empty_room_sim(start=(5.5, 3.0, 0.0))  # 0.5 m from the east wall, agent radius 0.2
    assert sim.step("forward")
    assert not sim.step("forward")
    assert sim.pose == pytest.approx((5.75, 3.0, 0.0))


def test_forward_is_blocked_by_obstacles():
    sim = empty_room_sim(blue_chair(4.0, 3.0), start=(3.0, 3.0, 0.0), goal="blue chair")
    moves = [sim.step("forward") for _ in range(4)]
    assert moves == [True, True, False, False]  # chair face at 3.75, agent radius 0.2
    assert sim.x == pytest.approx(3.5)


def test_distance_to_goal_is_euclidean_in_floor_plane():
    sim = empty_room_sim(red_ball(4.0, 5.0), start=(1.0, 1.0, 0.0))
    assert sim.distance_to_goal() == pytest.approx(5.0)
    assert not sim.success()
    sim.step("forward")
    assert sim.distance_to_goal() == pytest.approx(math.hypot(2.75, 4.0))


def test_render_shape_dtype_and_goal_colour_visible_when_facing_it():
    sim = empty_room_sim(red_ball(4.5, 3.0), start=(2.0, 3.0, 0.0))
    img = sim.render()
    a = np.asarray(img)
    assert img.size == SIZE and a.shape == (60, 80, 3) and a.dtype == np.uint8
    facing = red_pixels(img)
    assert facing > 10
    cols = np.nonzero(((a[..., 0] > 150) & (a[..., 1] < 80) & (a[..., 2] < 80)).any(axis=0))[0]
    assert abs(cols.mean() - 40) < 3  # straight ahead is the image centre
    for _ in range(12):
        sim.step("left")
    assert red_pixels(sim.render()) == 0  # facing away
    for _ in range(9):
        sim.step("left")  # yaw 315: the ball is 45 degrees to the left, at the left edge
    b = np.asarray(sim.render())
    cols = np.nonzero(((b[..., 0] > 150) & (b[..., 1] < 80) & (b[..., 2] < 80)).any(axis=0))[0]
    assert len(cols) and cols.mean() < 20


def test_nearer_goal_looks_bigger_and_occludes():
    far = red_pixels(empty_room_sim(red_ball(5.0, 3.0), start=(1.0, 3.0, 0.0)).render())
    near = red_pixels(empty_room_sim(red_ball(2.5, 3.0), start=(1.0, 3.0, 0.0)).render())
    assert near > 2 * far > 0
    hidden = empty_room_sim(red_ball(5.0, 3.0), green_plant(3.0, 3.0), start=(1.0, 3.0, 0.0)).render()
    assert red_pixels(hidden) < far / 2


def test_episodes_are_deterministic_and_valid():
    a, b, c = make_episodes(8, seed=1), make_episodes(8, seed=1), make_episodes(8, seed=2)
    assert a == b and a != c
    sim = NavSim(size=SIZE)
    for ep in a:
        assert ep.goal_text == GOALS[ep.goal_name] and ep.goal_name in GOALS
        sim.reset(ep)
        assert sim.room.free(ep.start[0], ep.start[1])
        assert sim.distance_to_goal() >= 1.5
    assert len({e.goal_name for e in make_episodes(30, seed=0)}) == 3


def test_rendering_is_deterministic():
    ep = make_episodes(1, seed=4)[0]
    sims = [NavSim(size=SIZE) for _ in range(2)]
    for s in sims:
        s.reset(ep)
    assert sims[0].render().tobytes() == sims[1].render().tobytes()


def test_rooms_hold_every_goal():
    room = make_room(7)
    assert {t.name for t in room.things if t.name} == set(GOALS)


def test_bad_use_raises_edgevr_error():
    sim = NavSim(size=SIZE)
    with pytest.raises(EdgevrError, match="reset"):
        sim.step("forward")
    sim = empty_room_sim()
    with pytest.raises(EdgevrError, match="unknown action"):
        sim.step("jump")
    with pytest.raises(EdgevrError, match="not in this room"):
        sim.reset(Episode("green plant", "go to the green plant", (1.0, 1.0, 0.0)))


def test_habitat_adapter_needs_habitat_sim(monkeypatch):
    monkeypatch.setitem(sys.modules, "habitat_sim", None)  # makes "import habitat_sim" fail
    with pytest.raises(EdgevrError, match="habitat-sim"):
        HabitatSim("scene.glb", goals={"red ball": (1.0, 2.0)})


# --- the last K views (edgevr eval --task navigation --history K) --------------------------------------------------
def test_history_keeps_the_last_k_views_oldest_first_and_settles_on_a_repeated_view():
    from edgevr.navsim import History

    sim = empty_room_sim(start=(3.0, 3.0, 0.0))
    h = History(3)
    h.observe(sim)
    views = [sim.render().tobytes()]
    for action in ("left", "left", "left"):
        sim.step(action)
        h.observe(sim, True)
        views.append(sim.render().tobytes())
    assert [f.tobytes() for f in h.frames] == views[-3:] and not h.settled
    h.observe(sim, False)  # the same view again, not re-rendered; settled once all 3 slots hold it
    assert h.frames[-1] is h.frames[-2] and not h.settled
    h.observe(sim, False)
    assert h.settled and len({f.tobytes() for f in h.frames}) == 1
    with pytest.raises(EdgevrError, match="k >= 1"):
        History(0)


def _nav_engine(monkeypatch):
    """The tiny Qwen engine, recording every plan the driver builds."""
    from conftest import tiny_backbone

    from edgevr.reasoner import resolve_reasoner
    from edgevr.runtime import Engine

    bb = tiny_backbone("tiny-qwen2.5-vl")
    eng = Engine(bb, resolve_reasoner("random:0", bb))
    plans, plan = [], eng.driver.plan
    monkeypatch.setattr(eng.driver, "plan", lambda *a, **kw: plans.append(plan(*a, **kw)) or plans[-1])
    return eng, plans


def _nav_run(tmp_path, name, engine, **kw):
    import json

    from edgevr.eval import EvalConfig, run_eval

    cfg = EvalConfig("navigation", episodes=1, max_steps=3, size=(32, 24), max_new_tokens=4,
                     out=str(tmp_path / name), **kw)
    run_eval(cfg, engine=engine, progress=False)
    return [json.loads(line) for line in (tmp_path / name / "records.jsonl").read_text().splitlines()][0]


def test_history_two_runs_an_episode_with_two_image_spans(tmp_path, monkeypatch):
    from edgevr.index import image_blocks

    eng, plans = _nav_engine(monkeypatch)
    rec = _nav_run(tmp_path, "h2", eng, history=2)
    steps = rec["steps"]
    assert rec["history"] == 2 and steps[0]["views"] == 1 and all(s["views"] == 2 for s in steps[1:])
    used = plans[1:]  # plans[0]: the up-front check that two views fit the context
    assert len(used) == len(steps) >= 2  # step 0 sees one view, so the window changes whatever it does
    bb = eng.bb
    for p, st in zip(used, steps):
        spans = int(image_blocks(p.pass1_ids, bb.image_token_id).max())
        assert spans == st["views"] and int(image_blocks(p.pass2_ids, bb.image_token_id).max()) == 2 * spans
    assert "your last 2 camera views, oldest first" in bb.tokenizer.decode(used[1].pass1_ids)


def test_history_one_is_the_single_view_path(tmp_path, monkeypatch):
    from edgevr.eval.navigation import PROMPT
    from edgevr.navsim import NavSim, make_episodes

    eng, plans = _nav_engine(monkeypatch)
    rec = _nav_run(tmp_path, "h1", eng)  # the default, --history 1
    assert rec["history"] == 1 and "views" not in rec["steps"][0]
    sim = NavSim(size=(32, 24))
    sim.reset(make_episodes(1, 0)[0])
    prompt = PROMPT.format(goal=sim.episode.goal_text)
    from edgevr.constants import ACTIONS
    from edgevr.constraint import Constraint, action_schema

    action = Constraint.json_schema(action_schema(ACTIONS))  # navigation is constrained to it by default
    for st in rec["steps"]:  # replaying the actions with one image and the old prompt gives the same replies
        assert eng.answer(sim.render(), prompt, max_new_tokens=4, constraint=action).answer == st["raw"]
        if st["action"]:
            sim.step(st["action"])


def test_bad_history_is_one_line(tmp_path, monkeypatch):
    from edgevr.cli import main

    args = ["eval", "--task", "navigation", "--episodes", "1", "--max-steps", "1", "--size", "32x24",
            "--out", str(tmp_path / "r")]
    for k in ("0", "-2"):
        assert main(args + ["--history", k]) == 2
    eng, _ = _nav_engine(monkeypatch)
    with pytest.raises(EdgevrError, match=r"--history 5000: the prompt is too long: .* with 5000 images"):
        _nav_run(tmp_path, "big", eng, history=5000)
