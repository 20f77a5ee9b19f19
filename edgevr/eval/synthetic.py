"""Synthetic evaluation data (`--data synthetic`), written under the run's data/ folder.

  intentions  the test split of edgevr.synth for (n, seed): the same rows and PNGs as `edgevr data synth`'s
              test.jsonl for that n and seed
  mementos    Mementos-style sequences from navsim: a robot in a furnished room follows a scripted motion
              program; the frames are the view at the start and after each segment; the description is
              templated from the program and the goal objects in view at the first and last frame
"""

from __future__ import annotations

import json
import math
import random
from pathlib import Path

from edgevr.errors import EdgevrError


def _write_jsonl(path: Path, rows: list[dict]) -> Path:
    path.write_text("".join(json.dumps(r, ensure_ascii=False) + "\n" for r in rows), encoding="utf-8")
    return path


def synthetic_intentions(out_dir: Path, n: int, seed: int, size, limit: int | None = None) -> Path:
    """test.jsonl + images/ under out_dir; only the test rows (the first `limit` of them) are rendered."""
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
        rows.append(s.row(rel))
    return _write_jsonl(out_dir / "test.jsonl", rows)


# Motion programs: (action, repeats) segments, one frame after each.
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
    """mementos.jsonl + frames/ under out_dir."""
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
        rows.append({"images": paths, "description": text})
    return _write_jsonl(out_dir / "mementos.jsonl", rows)
