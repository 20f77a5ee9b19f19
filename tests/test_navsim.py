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
