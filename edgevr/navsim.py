"""An offline object-goal navigation simulator: a 6 x 6 m room, a few pieces of furniture and
three coloured goal objects, seen through a numpy column ray-caster.

World frame: x east, y north, metres, floor plane only; yaw in degrees, 0 faces +x and positive
is counter-clockwise, so "left" adds 15 degrees. The camera sits 1 m above the floor, looks
horizontally and has a 90 degree horizontal field of view. Each image column casts one ray;
walls, boxes, cylinders and spheres are drawn as vertical spans with a z-buffer, over a
checkered floor and a plain ceiling.

Episodes are plain data (goal, start pose, layout seed) so that the same list can be replayed
in HabitatSim when habitat-sim is installed.
"""

import math
import random
from dataclasses import dataclass, field

import numpy as np
from PIL import Image

from edgevr.constants import ACTIONS
from edgevr.errors import EdgevrError

STEP_M = 0.25
TURN_DEG = 15.0
AGENT_RADIUS = 0.2
CAMERA_HEIGHT = 1.0
WALL_HEIGHT = 2.5
SUCCESS_DISTANCE = 1.0

GOALS = {"red ball": "go to the red ball", "blue chair": "go to the blue chair", "green plant": "go to the green plant"}


@dataclass
class Part:
    shape: str  # "box" (half extents hx, hy), "cylinder" or "sphere" (radius hx)
    hx: float
    hy: float
    z0: float
    z1: float
    colour: tuple
    dx: float = 0.0  # offset from the thing's centre
    dy: float = 0.0


@dataclass
class Thing:
    name: str  # goal name, or "" for furniture
    x: float
    y: float
    parts: list[Part]

    def blocks(self, x: float, y: float, radius: float) -> bool:
        for p in self.parts:
            cx, cy = self.x + p.dx, self.y + p.dy
            if p.shape == "box":
                qx = max(abs(x - cx) - p.hx, 0.0)
                qy = max(abs(y - cy) - p.hy, 0.0)
                if qx * qx + qy * qy < radius * radius:
                    return True
            elif math.hypot(x - cx, y - cy) < p.hx + radius:
                return True
        return False

    def extent(self) -> float:
        return max(math.hypot(abs(p.dx) + p.hx, abs(p.dy) + p.hy) for p in self.parts)


@dataclass
class Room:
    width: float = 6.0
    depth: float = 6.0
    things: list[Thing] = field(default_factory=list)
    wall_colours: tuple = ((200, 196, 182), (176, 188, 204), (204, 190, 170), (186, 200, 186))  # E, N, W, S

    def goal(self, name: str) -> Thing:
        for t in self.things:
            if t.name == name:
                return t
        raise EdgevrError(f"navsim: goal {name!r} is not in this room (has {[t.name for t in self.things if t.name]})")

    def free(self, x: float, y: float, radius: float = AGENT_RADIUS) -> bool:
        if not (radius <= x <= self.width - radius and radius <= y <= self.depth - radius):
            return False
        return not any(t.blocks(x, y, radius) for t in self.things)


def red_ball(x: float, y: float) -> Thing:
    return Thing("red ball", x, y, [Part("sphere", 0.22, 0.22, 0.0, 0.44, (220, 30, 30))])


def blue_chair(x: float, y: float, back: int = 0) -> Thing:
    bx, by = [(0.22, 0.0), (0.0, 0.22), (-0.22, 0.0), (0.0, -0.22)][back % 4]
    return Thing("blue chair", x, y, [
        Part("box", 0.25, 0.25, 0.0, 0.48, (30, 70, 210)),
        Part("box", 0.03 if bx else 0.25, 0.25 if bx else 0.03, 0.48, 1.0, (20, 50, 170), dx=bx, dy=by),
    ])


def green_plant(x: float, y: float) -> Thing:
    return Thing("green plant", x, y, [
        Part("cylinder", 0.18, 0.18, 0.0, 0.4, (150, 90, 50)),
        Part("cylinder", 0.3, 0.3, 0.4, 1.3, (40, 170, 50)),
    ])


FURNITURE = {
    "table": lambda x, y: Thing("", x, y, [Part("box", 0.6, 0.4, 0.0, 0.75, (130, 95, 60))]),
    "shelf": lambda x, y: Thing("", x, y, [Part("box", 0.2, 0.6, 0.0, 1.8, (110, 105, 100))]),
    "sofa": lambda x, y: Thing("", x, y, [Part("box", 0.8, 0.4, 0.0, 0.8, (170, 150, 120))]),
    "cabinet": lambda x, y: Thing("", x, y, [Part("box", 0.35, 0.35, 0.0, 1.1, (90, 80, 70))]),
}


def make_room(seed: int) -> Room:
    """Three goals and two or three pieces of furniture at non-overlapping random places."""
    rng = random.Random(f"edgevr-navroom:{seed}")
    room = Room()
    wanted = [lambda x, y: red_ball(x, y), lambda x, y: blue_chair(x, y, rng.randrange(4)),
              lambda x, y: green_plant(x, y)]
    wanted += [FURNITURE[k] for k in rng.sample(sorted(FURNITURE), rng.randint(2, 3))]
    for build in wanted:
        for _ in range(200):
            t = build(rng.uniform(0.8, room.width - 0.8), rng.uniform(0.8, room.depth - 0.8))
            clear = all(math.hypot(t.x - o.x, t.y - o.y) > t.extent() + o.extent() + 0.6 for o in room.things)
            if clear:
                room.things.append(t)
                break
    return room


@dataclass
class Episode:
    goal_name: str
    goal_text: str
    start: tuple[float, float, float]  # x, y, yaw in degrees
    layout_seed: int = 0
    id: str = ""


def make_episodes(n: int, seed: int) -> list[Episode]:
    """n episodes, each with its own room layout, a goal and a free start at least 1.5 m away."""
    rng = random.Random(f"edgevr-navepisodes:{seed}")
    episodes = []
    for i in range(n):
        layout = rng.randrange(2**31)
        room = make_room(layout)
        goal = room.goal(rng.choice(sorted(GOALS)))
        for _ in range(1000):
            x, y = rng.uniform(0.4, room.width - 0.4), rng.uniform(0.4, room.depth - 0.4)
            if room.free(x, y) and math.hypot(x - goal.x, y - goal.y) >= 1.5:
                break
        else:
            raise EdgevrError(f"navsim: no free start position in layout {layout}")
        yaw = TURN_DEG * rng.randrange(int(360 / TURN_DEG))
        episodes.append(Episode(goal.name, GOALS[goal.name], (round(x, 3), round(y, 3), yaw), layout, f"{seed}-{i}"))
    return episodes


class NavSim:
    """reset(episode), then step(action) / render() / distance_to_goal(). Pass room to use a fixed
    layout instead of the episode's layout_seed (handy for tests)."""

    def __init__(self, size: tuple[int, int] = (160, 120), fov_deg: float = 90.0, room: Room | None = None):
        self.size = (int(size[0]), int(size[1]))
        if self.size[0] < 8 or self.size[1] < 8:
            raise EdgevrError(f"navsim: render size {self.size[0]}x{self.size[1]} is too small")
        if not 10.0 <= fov_deg <= 170.0:
            raise EdgevrError(f"navsim: fov_deg must be between 10 and 170, got {fov_deg}")
        self.fov_deg = fov_deg
        self.fixed_room = room
        self.room: Room | None = None
        self.episode: Episode | None = None
        self.x = self.y = self.yaw_deg = 0.0

    def reset(self, episode: Episode) -> None:
        self.room = self.fixed_room or make_room(episode.layout_seed)
        self.room.goal(episode.goal_name)
        self.episode = episode
        self.x, self.y, self.yaw_deg = float(episode.start[0]), float(episode.start[1]), float(episode.start[2]) % 360.0

    @property
    def pose(self) -> tuple[float, float, float]:
        return self.x, self.y, self.yaw_deg

    def _need_episode(self) -> None:
        if self.episode is None:
            raise EdgevrError("navsim: call reset(episode) first")

    def step(self, action: str) -> bool:
        """Applies one action; returns whether the pose changed (False when a move is blocked)."""
        self._need_episode()
        if action not in ACTIONS:
            raise EdgevrError(f"navsim: unknown action {action!r} (expected one of {', '.join(ACTIONS)})")
        if action == "stay":
            return False
        if action in ("left", "right"):
            self.yaw_deg = (self.yaw_deg + (TURN_DEG if action == "left" else -TURN_DEG)) % 360.0
            return True
        a = math.radians(self.yaw_deg)
        nx, ny = self.x + STEP_M * math.cos(a), self.y + STEP_M * math.sin(a)
        if not self.room.free(nx, ny):
            return False
        self.x, self.y = nx, ny
        return True

    def distance_to_goal(self) -> float:
        self._need_episode()
        g = self.room.goal(self.episode.goal_name)
        return math.hypot(self.x - g.x, self.y - g.y)

    def success(self, radius: float = SUCCESS_DISTANCE) -> bool:
        return self.distance_to_goal() <= radius

    def render(self) -> Image.Image:
        self._need_episode()
        return Image.fromarray(render_view(self.room, self.x, self.y, self.yaw_deg, self.size, self.fov_deg))


class History:
    """The last k observations of an episode, oldest first. A step that leaves the pose unchanged observes the
    same view again (not re-rendered: the view is a function of the pose)."""

    def __init__(self, k: int):
        if k < 1:
            raise EdgevrError(f"navsim: a history holds k >= 1 views, got {k}")
        self.k, self.views, self.moves = k, [], 0  # views: (moves before the view, image)

    def observe(self, sim, moved: bool = True) -> None:
        """The view after a step (the start view first); moved: whether the step changed the pose."""
        self.moves += bool(moved and self.views)
        view = self.views[-1] if self.views and not moved else (self.moves, sim.render())
        self.views = (self.views + [view])[-self.k:]

    @property
    def frames(self) -> list:
        return [im for _, im in self.views]

    @property
    def settled(self) -> bool:
        """Observing the same view again leaves the window as it is, so the next input repeats this one."""
        return len(self.views) == self.k and all(m == self.moves for m, _ in self.views)


STOP_DISTANCE = 0.7  # the expert says "stay" within this distance of the goal's centre (success: SUCCESS_DISTANCE)


def free_mask(room: Room, xs: np.ndarray, ys: np.ndarray, radius: float = AGENT_RADIUS) -> np.ndarray:
    """Room.free at every point of the arrays xs, ys (same shape), vectorised."""
    ok = (xs >= radius) & (xs <= room.width - radius) & (ys >= radius) & (ys <= room.depth - radius)
    for t in room.things:
        for p in t.parts:
            cx, cy = t.x + p.dx, t.y + p.dy
            if p.shape == "box":
                qx = np.maximum(np.abs(xs - cx) - p.hx, 0.0)
                qy = np.maximum(np.abs(ys - cy) - p.hy, 0.0)
                ok &= qx * qx + qy * qy >= radius * radius
            else:
                ok &= np.hypot(xs - cx, ys - cy) >= p.hx + radius
    return ok


class Expert:
    """A shortest-path policy on the simulator's true state (no image): the geodesic distance to the goal region
    (free floor within `stop` - `cell` m of the goal's centre) over free grid cells of `cell` m, 8-connected; at
    each pose, of the 360 / TURN_DEG headings the agent can turn to, the one whose forward step lands lowest on that
    field (steps that Room.free refuses are never taken). "stay" within `stop` m of the goal's centre; "forward"
    when the current heading's step is within `tol` m of the best and gets nearer; otherwise a turn toward the best
    heading, the shorter way (left when both are as short)."""

    def __init__(self, room: Room, goal_name: str, stop: float = STOP_DISTANCE, cell: float = 0.05,
                 tol: float = 0.02):
        self.room, self.stop, self.cell, self.tol = room, stop, cell, tol
        g = room.goal(goal_name)
        self.gx, self.gy = g.x, g.y
        nx, ny = int(round(room.width / cell)), int(round(room.depth / cell))
        xs, ys = np.meshgrid((np.arange(nx) + 0.5) * cell, (np.arange(ny) + 0.5) * cell, indexing="ij")
        free = free_mask(room, xs, ys)
        # the field's region a cell inside the stop radius: the field's low end is then always past "stay"
        d = np.where(free & (np.hypot(xs - g.x, ys - g.y) <= stop - cell), 0.0, np.inf)
        if not np.isfinite(d).any():
            raise EdgevrError(f"navsim: no free floor within {stop} m of the {goal_name}")
        pad = np.full((nx + 2, ny + 2), np.inf)
        moves = [(di, dj, cell * math.hypot(di, dj)) for di in (-1, 0, 1) for dj in (-1, 0, 1) if di or dj]
        while True:  # Bellman-Ford sweeps of the 8 neighbours until nothing shortens: exact on this grid graph
            pad[1:-1, 1:-1] = d
            best = d.copy()
            for di, dj, w in moves:
                best = np.minimum(best, pad[1 + di:nx + 1 + di, 1 + dj:ny + 1 + dj] + w)
            best = np.where(free, best, np.inf)
            if np.array_equal(best, d):
                break
            d = best
        self.field = d

    def value(self, x: float, y: float) -> float:
        """The field at a point: the least, over the 3 x 3 cells around it, of the cell's value plus the way to it."""
        i, j, c = int(x / self.cell), int(y / self.cell), self.cell
        best = math.inf
        for a in range(max(i - 1, 0), min(i + 2, self.field.shape[0])):
            for b in range(max(j - 1, 0), min(j + 2, self.field.shape[1])):
                best = min(best, self.field[a, b] + math.hypot(x - (a + 0.5) * c, y - (b + 0.5) * c))
        return best

    def act(self, x: float, y: float, yaw_deg: float) -> str:
        if math.hypot(x - self.gx, y - self.gy) <= self.stop:
            return "stay"
        turns = int(round(360 / TURN_DEG))
        ahead = []  # (field after the step, turns to reach that heading: + left, - right)
        for k in range(turns):
            a = math.radians(yaw_deg + k * TURN_DEG)
            nx, ny = x + STEP_M * math.cos(a), y + STEP_M * math.sin(a)
            if self.room.free(nx, ny):
                ahead.append((self.value(nx, ny), k if k <= turns // 2 else k - turns))
        if not ahead:
            return "left"
        best, turn = min(ahead, key=lambda v: (v[0], abs(v[1]), -v[1]))
        here = next((v for v, t in ahead if t == 0), math.inf)
        if here <= best + self.tol and here < self.value(x, y):
            return "forward"
        return "left" if turn > 0 or (turn == 0 and best >= self.value(x, y)) else "right"


def _fog(perp: np.ndarray) -> np.ndarray:
    return np.clip(1.12 - 0.07 * perp, 0.45, 1.0)


def render_view(room: Room, x: float, y: float, yaw_deg: float, size=(160, 120), fov_deg: float = 90.0) -> np.ndarray:
    """(H, W, 3) uint8 egocentric view from (x, y) looking along yaw_deg."""
    W, H = size
    f = (W / 2) / math.tan(math.radians(fov_deg) / 2)
    horizon = H / 2
    rel = np.arctan2(W / 2 - (np.arange(W) + 0.5), f)  # column 0 is the leftmost, most counter-clockwise ray
    ang = math.radians(yaw_deg) + rel
    dx, dy, cos_rel = np.cos(ang), np.sin(ang), np.cos(rel)
    rows = (np.arange(H) + 0.5)[:, None]

    img = np.empty((H, W, 3), np.float64)
    img[: int(horizon)] = np.array([232, 230, 226]) * np.linspace(0.8, 0.95, int(horizon))[:, None, None]
    below = rows[int(horizon):, 0] - horizon
    perp = f * CAMERA_HEIGHT / below[:, None]  # floor distance per row
    fx, fy = x + perp / cos_rel * dx, y + perp / cos_rel * dy
    checker = ((np.floor(fx / 0.5) + np.floor(fy / 0.5)) % 2)[..., None]
    floor = np.where(checker > 0, np.array([150, 136, 118]), np.array([128, 114, 98]))
    img[int(horizon):] = floor * _fog(perp)[..., None]
    zbuf = np.full((H, W), np.inf)

    def paint(t, z0, z1, colour, shade):
        # t: distance along each ray (inf = miss); z0/z1: span heights; colour (3,) or (W, 3)
        with np.errstate(divide="ignore", invalid="ignore"):
            p = t * cos_rel
            top = horizon - f * (z1 - CAMERA_HEIGHT) / p
            bot = horizon + f * (CAMERA_HEIGHT - z0) / p
        hit = np.isfinite(p) & (p > 1e-6)
        mask = hit[None, :] & (rows >= top) & (rows < bot) & (p[None, :] < zbuf)
        col = np.broadcast_to(np.asarray(colour, np.float64), (W, 3)) * (shade * _fog(np.where(hit, p, 0)))[:, None]
        img[mask] = np.broadcast_to(col[None], (H, W, 3))[mask]
        zbuf[mask] = np.broadcast_to(p[None], (H, W))[mask]

    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(dx > 0, (room.width - x) / dx, np.where(dx < 0, -x / dx, np.inf))
        ty = np.where(dy > 0, (room.depth - y) / dy, np.where(dy < 0, -y / dy, np.inf))
    walls = np.asarray(room.wall_colours, np.float64)
    on_x = tx < ty
    wall_colour = np.where(on_x[:, None], np.where((dx > 0)[:, None], walls[0], walls[2]),
                           np.where((dy > 0)[:, None], walls[1], walls[3]))
    paint(np.minimum(tx, ty), 0.0, WALL_HEIGHT, wall_colour, np.where(on_x, 1.0, 0.85))

    for thing in room.things:
        for part in thing.parts:
            cx, cy = thing.x + part.dx, thing.y + part.dy
            with np.errstate(divide="ignore", invalid="ignore"):
                if part.shape == "box":
                    ax = np.stack([(cx - part.hx - x) / dx, (cx + part.hx - x) / dx])
                    ay = np.stack([(cy - part.hy - y) / dy, (cy + part.hy - y) / dy])
                    ax = np.where(np.isnan(ax), -np.inf, ax)
                    ay = np.where(np.isnan(ay), -np.inf, ay)
                    nx, ny = ax.min(0), ay.min(0)
                    near, far = np.maximum(nx, ny), np.minimum(ax.max(0), ay.max(0))
                    t = np.where((near <= far) & (near > 0), near, np.inf)
                    paint(t, part.z0, part.z1, part.colour, np.where(nx > ny, 1.0, 0.8))
                else:
                    ox, oy = x - cx, y - cy
                    b = ox * dx + oy * dy
                    miss2 = ox * ox + oy * oy - b * b  # squared distance from the centre to the ray
                    half = np.sqrt(np.maximum(part.hx ** 2 - miss2, 0.0))
                    inside = miss2 <= part.hx ** 2
                    ratio = half / part.hx
                    if part.shape == "cylinder":
                        t = np.where(inside & (-b - half > 0), -b - half, np.inf)
                        paint(t, part.z0, part.z1, part.colour, 0.55 + 0.45 * ratio)
                    else:
                        zc = (part.z0 + part.z1) / 2
                        t = np.where(inside & (-b > 0), -b, np.inf)
                        paint(t, zc - half, zc + half, part.colour, 0.5 + 0.5 * ratio)
    return np.clip(img, 0, 255).astype(np.uint8)


class HabitatSim:
    """The same reset/step/render/distance_to_goal interface on a habitat-sim scene.

    habitat-sim is imported lazily; without it the constructor raises EdgevrError. Habitat is
    y-up with the agent looking along -z; our floor point (x, y) maps to habitat (x, h, -y) and
    our yaw to a rotation of (yaw - 90) degrees about +y. goals maps goal names to (x, y) in our
    floor frame. Forward/turn amounts are the same STEP_M / TURN_DEG. Untested here: it needs
    habitat-sim and a scene file.
    """

    _ACTIONS = {"forward": "move_forward", "left": "turn_left", "right": "turn_right"}

    def __init__(self, scene: str, goals: dict[str, tuple[float, float]], size: tuple[int, int] = (160, 120),
                 fov_deg: float = 90.0, floor_height: float = 0.0):
        try:
            import habitat_sim
        except ImportError:
            raise EdgevrError("navsim: HabitatSim needs habitat-sim (conda install habitat-sim -c aihabitat)") from None
        self._hs = habitat_sim
        self.goals, self.floor_height = dict(goals), floor_height
        self.episode: Episode | None = None
        sim_cfg = habitat_sim.SimulatorConfiguration()
        sim_cfg.scene_id = scene
        rgb = habitat_sim.CameraSensorSpec()
        rgb.uuid, rgb.sensor_type = "rgb", habitat_sim.SensorType.COLOR
        rgb.resolution, rgb.position, rgb.hfov = [size[1], size[0]], [0.0, CAMERA_HEIGHT, 0.0], fov_deg
        agent_cfg = habitat_sim.agent.AgentConfiguration()
        agent_cfg.sensor_specifications = [rgb]
        spec, act = habitat_sim.agent.ActionSpec, habitat_sim.agent.ActuationSpec
        agent_cfg.action_space = {
            "move_forward": spec("move_forward", act(amount=STEP_M)),
            "turn_left": spec("turn_left", act(amount=TURN_DEG)),
            "turn_right": spec("turn_right", act(amount=TURN_DEG)),
        }
        self.sim = habitat_sim.Simulator(habitat_sim.Configuration(sim_cfg, [agent_cfg]))
        self.agent = self.sim.get_agent(0)

    def reset(self, episode: Episode) -> None:
        if episode.goal_name not in self.goals:
            raise EdgevrError(f"navsim: goal {episode.goal_name!r} has no position in this habitat scene")
        from habitat_sim.utils.common import quat_from_angle_axis

        x, y, yaw = episode.start
        state = self._hs.AgentState()
        state.position = np.array([x, self.floor_height, -y], np.float32)
        state.rotation = quat_from_angle_axis(math.radians(yaw - 90.0), np.array([0.0, 1.0, 0.0]))
        self.agent.set_state(state)
        self.episode = episode

    def step(self, action: str) -> bool:
        if action not in ACTIONS:
            raise EdgevrError(f"navsim: unknown action {action!r} (expected one of {', '.join(ACTIONS)})")
        if action == "stay":
            return False
        before = self.agent.get_state().position.copy()
        self.sim.step(self._ACTIONS[action])
        return action != "forward" or bool(np.any(self.agent.get_state().position != before))

    def distance_to_goal(self) -> float:
        p = self.agent.get_state().position
        gx, gy = self.goals[self.episode.goal_name]
        return math.hypot(float(p[0]) - gx, -float(p[2]) - gy)

    def render(self) -> Image.Image:
        return Image.fromarray(np.asarray(self.sim.get_sensor_observations()["rgb"])[..., :3])
