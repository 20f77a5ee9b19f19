"""Deterministic synthetic frame sequences whose description needs the order of the frames (Mementos-style,
`edgevr eval --task mementos --data synthetic-order`).

The robot's camera watches one person in a room (edgevr.synth's background and person drawing). Each frame is a
state: how far the person stands (1 far at the back of the room .. 0 close to the camera) and whether one hand is
up (waving). A sequence is one of four scripts: approaches then waves, waves then walks away, waves then
approaches, walks away then waves; each is another's frames in reverse, so reversing the frames changes the
correct description. The description is derived from the states alone (describe), the same seed gives
byte-identical PNGs.
"""

from __future__ import annotations

import json
import random
from dataclasses import dataclass
from pathlib import Path

from PIL import Image, ImageDraw

from edgevr.errors import EdgevrError
from edgevr.synth import HAIRS, PANTS, SHIRTS, SKINS, Person, _check_size, _draw_background, _draw_person

# (first phase, second phase): the base scripts; the other two are their frames reversed.
SCRIPTS = ("approach_wave", "wave_approach")
EVENTS = {"approach": "walks up to the robot", "leave": "walks away from the robot", "wave": "waves at the robot"}


@dataclass(frozen=True)
class State:
    dist: float  # 1 far .. 0 near
    waving: bool


@dataclass
class Sequence:
    id: str
    frames: list[Image.Image]
    states: list[State]
    description: str


def script_states(script: str, n_frames: int, n_wave: int, reverse: bool) -> list[State]:
    """approach_wave: n_frames - n_wave frames walking from far to near, then n_wave frames waving near;
    wave_approach: n_wave frames waving far, then walking from far to near. reverse: the frames backwards."""
    walk = n_frames - n_wave
    if walk < 2 or n_wave < 1:
        raise EdgevrError(f"synth_seq: {n_frames} frames cannot hold {n_wave} waving and 2 walking frames")
    steps = [State(1.0 - i / (walk - 1), False) for i in range(walk)]
    if script == "approach_wave":
        states = steps + [State(0.0, True)] * n_wave
    elif script == "wave_approach":
        states = [State(1.0, True)] * n_wave + steps
    else:
        raise EdgevrError(f"synth_seq: unknown script {script!r}; use one of {', '.join(SCRIPTS)}")
    return states[::-1] if reverse else states


def describe(states: list[State]) -> str:
    """The reference description of a state sequence, events in frame order ("..., then ...")."""
    events = ["wave"] if states[0].waving else []
    for a, b in zip(states, states[1:]):
        if b.dist < a.dist:
            events.append("approach")
        elif b.dist > a.dist:
            events.append("leave")
        if b.waving and not a.waving:
            events.append("wave")
    events = [e for i, e in enumerate(events) if i == 0 or e != events[i - 1]]
    if not events:
        return "A person stands still in front of the robot."
    end = "close to" if states[-1].dist < 0.5 else "far from"
    return "A person " + ", then ".join(EVENTS[e] for e in events) + f". At the end the person is {end} the robot."


def render_frame(seed_key: str, state: State, side: int, size: tuple[int, int]) -> Image.Image:
    """One frame: the sequence's room and person (both from seed_key, so every frame shares them) in `state`.
    side -1/+1: the half of the view the person stands in."""
    W0, H0 = size
    ss = 2
    W, H = W0 * ss, H0 * ss
    img = Image.new("RGB", (W, H))
    d = ImageDraw.Draw(img, "RGBA")
    rng = random.Random(seed_key)
    horizon = H * rng.uniform(0.55, 0.6)
    _draw_background(d, rng, W, H, horizon)
    near = 1.0 - state.dist
    height = H * (0.32 + 0.55 * near)
    feet = horizon + (H * 0.985 - horizon) * (0.25 + 0.75 * near)
    x = W * (0.5 + side * (0.22 - 0.1 * near) + rng.uniform(-0.03, 0.03))
    p = Person(x=x, feet=feet, height=height, facing=-side, shirt=rng.choice(SHIRTS), pants=rng.choice(PANTS),
               skin=rng.choice(SKINS), hair=rng.choice(HAIRS), pose="calm_signal" if state.waving else "wait")
    _draw_person(d, p)
    return img.reduce(ss)


def make_sequence(i: int, seed: int, size: tuple[int, int] = (320, 240)) -> Sequence:
    """Sequence i of a seed: the four scripts cycle (approach-wave, wave-approach, and each reversed)."""
    rng = random.Random(f"edgevr-synth-seq:{seed}:{i}")
    script, reverse = SCRIPTS[i % 2], bool((i // 2) % 2)
    n_frames = rng.randint(4, 6)
    states = script_states(script, n_frames, rng.randint(1, 2), reverse)
    side = rng.choice((-1, 1))
    key = f"edgevr-synth-seq-scene:{seed}:{i}"
    return Sequence(f"q{seed}_{i:05d}", [render_frame(key, s, side, size) for s in states], states,
                    describe(states))


def write_sequences(out_dir, n: int, seed: int, size: tuple[int, int] = (320, 240)) -> Path:
    """mementos.jsonl ({"images": [...], "description"}) + frames/ under out_dir; returns the JSONL path."""
    size = _check_size(size)
    if n < 1:
        raise EdgevrError(f"synth_seq: n must be >= 1, got {n}")
    out = Path(out_dir)
    (out / "frames").mkdir(parents=True, exist_ok=True)
    lines = []
    for i in range(n):
        s = make_sequence(i, seed, size)
        paths = []
        for j, f in enumerate(s.frames):
            paths.append(f"frames/{s.id}_{j}.png")
            f.save(out / paths[-1], format="PNG")
        lines.append(json.dumps({"images": paths, "description": s.description}) + "\n")
    path = out / "mementos.jsonl"
    path.write_text("".join(lines), encoding="utf-8")
    return path
