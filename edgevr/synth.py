"""Deterministic synthetic social scenes for the intention task.

A robot stands behind an information desk talking to a visitor (person A, next to the desk).
A second person (B) on the left or right shows one of five behaviours:

  wait                    stands back, arms down
  interrupt               walks up close, leans in and reaches towards the robot (motion lines)
  calm_signal             stands back and raises one hand
  urgent_signal           stands back, both arms up, waving marks and an exclamation mark
  interact_while_waiting  stands back, busy with a phone held in both hands, looking down

Each sample carries a 4-option question built like the paper's intention set: every behaviour
has a pool of captions with a {side} placeholder; the options are one caption of the true
behaviour plus one caption from each of three other behaviours, shuffled, all naming the same
side. Rendering is supersampled 2x with PIL and only depends on the seed, so the same seed
gives byte-identical PNGs.

people=True (`edgevr data synth --people`, make_people_sample) is the people split, where the question names one
of two or three people (see its section below).

hard=True (`edgevr data synth --hard`) draws from its own random stream a harder split: person B is
smaller, a busy bystander (one of the non-interrupting behaviours) stands on the visitor's side, a
plant may hide B's lower body, and the frame has lower contrast. The default split is unchanged.
"""

import argparse
import json
import random
from dataclasses import dataclass, field
from pathlib import Path

from PIL import Image, ImageDraw, ImageEnhance

from edgevr.cliargs import POSITIVE_INT, SEED, out_dir, size_type
from edgevr.errors import EdgevrError

BEHAVIOURS = ("wait", "interrupt", "calm_signal", "urgent_signal", "interact_while_waiting")
SIDES = ("left", "right")

CAPTIONS = {
    "wait": (
        "The person on the {side} is waiting patiently for their turn.",
        "The person on the {side} stands back and waits without trying to get the robot's attention.",
        "The person on the {side} is quietly queuing until the robot is free.",
    ),
    "interrupt": (
        "The person on the {side} is approaching the desk to interrupt the conversation.",
        "The person on the {side} is cutting in, leaning towards the robot while it is busy.",
        "The person on the {side} walks up to the robot to interrupt the current visitor.",
    ),
    "calm_signal": (
        "The person on the {side} calmly raises one hand to get the robot's attention.",
        "The person on the {side} politely signals to the robot that they would like help next.",
        "The person on the {side} lifts a hand to gently signal the robot.",
    ),
    "urgent_signal": (
        "The person on the {side} waves both arms urgently to get the robot's attention.",
        "The person on the {side} is signalling that they need help immediately.",
        "The person on the {side} frantically waves at the robot because it is urgent.",
    ),
    "interact_while_waiting": (
        "The person on the {side} is busy with their phone while waiting for their turn.",
        "The person on the {side} is using their phone while waiting to talk to the robot.",
        "The person on the {side} is occupied with something else while they wait.",
    ),
}

QUESTIONS = (
    "The robot at the information desk is already talking with a visitor. What is the other person doing?",
    "A robot at a reception desk is busy helping someone. What is the second person doing?",
    "The robot is in a conversation at the information desk. How is the other person behaving?",
)

WALLS = [(222, 214, 196), (198, 214, 226), (226, 206, 200), (206, 224, 204), (232, 228, 214), (210, 204, 226)]
FLOORS = [(150, 128, 104), (120, 120, 126), (168, 150, 120), (104, 112, 100), (140, 110, 96)]
DESKS = [(122, 84, 52), (160, 118, 74), (96, 96, 104), (186, 170, 150)]
SHIRTS = [(200, 40, 40), (40, 90, 190), (40, 150, 70), (230, 170, 30), (130, 60, 160), (20, 150, 160),
          (230, 110, 30), (90, 90, 90), (240, 240, 240), (160, 30, 90)]
PANTS = [(40, 44, 70), (30, 30, 30), (90, 70, 50), (70, 80, 90), (120, 110, 90)]
SKINS = [(250, 215, 185), (224, 172, 130), (190, 130, 90), (140, 90, 60), (100, 66, 44)]
HAIRS = [(30, 24, 20), (80, 50, 30), (180, 140, 70), (120, 120, 120), (150, 60, 30)]
ACCENTS = [(40, 140, 230), (230, 120, 40), (60, 180, 120), (200, 60, 160)]
SHIRT_NAMES = ("red", "blue", "green", "yellow", "purple", "teal", "orange", "grey", "white", "magenta")
ACCENT_NAMES = ("blue", "orange", "green", "pink")
BYSTANDER_POSES = ("wait", "calm_signal", "urgent_signal", "interact_while_waiting")


@dataclass
class MCQSample:
    """A rendered scene and its 4-option question (an intentions row once its image is saved)."""

    id: str
    image: Image.Image
    question: str
    options: list[str]
    answer: int
    answer_text: str
    label: str  # the behaviour asked about

    def row(self, image_path: str) -> dict:
        return {"image": image_path, "question": self.question, "options": self.options, "answer": self.answer,
                "label": self.label, "answer_text": self.answer_text}


@dataclass
class Sample(MCQSample):
    side: str
    info: dict = field(default_factory=dict)  # what render_scene drew (colours, wall items, hard-mode extras)

    def row(self, image_path: str) -> dict:
        return super().row(image_path) | {"side": self.side}


def format_mcq(question: str, options: list[str]) -> str:
    lines = [question.strip()]
    lines += [f"{chr(65 + i)}) {o}" for i, o in enumerate(options)]
    letters = ", ".join(chr(65 + i) for i in range(len(options)))
    lines.append(f"Answer with the letter of the correct option ({letters}).")
    return "\n".join(lines)


def build_mcq(rng: random.Random, label: str, side: str) -> tuple[list[str], int]:
    others = rng.sample([b for b in BEHAVIOURS if b != label], 3)
    chosen = [label] + others
    options = [rng.choice(CAPTIONS[b]).format(side=side) for b in chosen]
    order = list(range(4))
    rng.shuffle(order)
    return [options[k] for k in order], order.index(0)


def _jitter(rng: random.Random, colour, amount: int = 14):
    return tuple(max(0, min(255, c + rng.randint(-amount, amount))) for c in colour)


# Arm poses: (elbow, hand) offsets from the shoulder, in units of body height; +x points towards
# the desk, +y points up. "near" is the arm on the desk side.
REST = ((0.03, -0.17), (0.04, -0.33))
ARMS = {
    "wait": (REST, REST),
    "calm_signal": (((0.06, 0.15), (0.08, 0.32)), REST),
    "urgent_signal": (((0.13, 0.12), (0.18, 0.29)), ((0.13, 0.12), (0.18, 0.29))),
    "interrupt": (((0.15, -0.03), (0.31, 0.01)), ((0.08, -0.15), (0.16, -0.27))),
    "interact_while_waiting": (((0.02, -0.17), (-0.07, -0.07)), ((0.02, -0.17), (-0.07, -0.07))),
    "talking": (((0.06, -0.15), (0.18, -0.09)), REST),
}


@dataclass
class Person:
    x: float  # feet centre, pixels
    feet: float
    height: float
    facing: int  # +1 faces right
    shirt: tuple
    pants: tuple
    skin: tuple
    hair: tuple
    pose: str
    lean: float = 0.0


def _draw_person(d: ImageDraw.ImageDraw, p: Person) -> None:
    h, f = p.height, p.facing

    def pt(bx: float, by: float) -> tuple[float, float]:
        # body coordinates -> pixels; the lean shears everything above the hips forward
        if by > 0.47:
            bx += p.lean * (by - 0.47)
        return (p.x + f * bx * h, p.feet - by * h)

    lw = max(2, int(0.06 * h))
    d.ellipse([p.x - 0.16 * h, p.feet - 0.025 * h, p.x + 0.16 * h, p.feet + 0.025 * h], fill=(0, 0, 0, 60))
    for sx in (-0.045, 0.045):
        d.line([pt(sx * 0.9, 0.47), pt(sx * 1.3, 0.03)], fill=p.pants, width=int(lw * 1.3))
        a, b = pt(sx * 1.3, 0.03), pt(sx * 1.3 + 0.05, 0.0)
        d.line([a, b], fill=(30, 30, 30), width=lw)
    d.polygon([pt(-0.11, 0.80), pt(0.11, 0.80), pt(0.09, 0.46), pt(-0.09, 0.46)], fill=p.shirt)

    near, far = ARMS[p.pose]
    # the far arm's offsets are mirrored, so "outwards" means away from the body on both sides
    for shoulder_x, mirror, (elbow, hand) in ((0.10, 1, near), (-0.10, -1, far)):
        s = pt(shoulder_x, 0.79)
        e = pt(shoulder_x + mirror * elbow[0], 0.79 + elbow[1])
        w = pt(shoulder_x + mirror * hand[0], 0.79 + hand[1])
        d.line([s, e], fill=p.shirt, width=lw)
        d.line([e, w], fill=p.skin, width=int(lw * 0.85))
        r = 0.03 * h
        d.ellipse([w[0] - r, w[1] - r, w[0] + r, w[1] + r], fill=p.skin)

    hx, hy = pt(0.0, 0.89)
    r = 0.085 * h
    d.ellipse([hx - r, hy - r, hx + r, hy + r], fill=p.skin)
    d.chord([hx - r, hy - r, hx + r, hy + r * 0.6], 180, 360, fill=p.hair)
    eye_dy = 0.35 * r if p.pose == "interact_while_waiting" else 0.0
    er = max(1.0, 0.12 * r)
    for ex in (0.25, 0.65):
        cx, cy = hx + f * ex * r, hy + eye_dy
        d.ellipse([cx - er, cy - er, cx + er, cy + er], fill=(20, 20, 20))

    if p.pose == "interact_while_waiting":
        px, py = pt(0.03, 0.75)
        pw, ph = 0.035 * h, 0.055 * h
        d.rectangle([px - pw, py - ph, px + pw, py + ph], fill=(25, 25, 30))
        d.rectangle([px - pw * 0.7, py - ph * 0.8, px + pw * 0.7, py + ph * 0.75], fill=(150, 210, 255))
    elif p.pose == "urgent_signal":
        for bx in (0.28, -0.28):
            cx, cy = pt(bx, 1.10)
            start, end = (-60, 60) if bx * f > 0 else (120, 240)
            for k in (1, 2):
                rr = 0.05 * h * k
                d.arc([cx - rr, cy - rr, cx + rr, cy + rr], start, end, fill=(230, 40, 30), width=max(2, lw // 2))
        ex, ey = pt(0.0, 1.12)
        d.line([(ex, ey - 0.09 * h), (ex, ey - 0.01 * h)], fill=(230, 40, 30), width=max(3, lw))
        d.ellipse([ex - lw * 0.5, ey + 0.01 * h, ex + lw * 0.5, ey + 0.01 * h + lw], fill=(230, 40, 30))
    elif p.pose == "interrupt":
        for k, by in enumerate((0.55, 0.68, 0.35)):
            a, b = pt(-0.20 - 0.04 * k, by), pt(-0.42 - 0.04 * k, by)
            d.line([a, b], fill=(80, 80, 80), width=max(2, lw // 2))


def _draw_robot(d: ImageDraw.ImageDraw, cx: float, desk_top: float, H: float, accent: tuple) -> None:
    u = H / 360
    body = (236, 238, 242)
    d.rounded_rectangle([cx - 30 * u, desk_top - 68 * u, cx + 30 * u, desk_top + 5 * u], radius=10 * u, fill=body,
                        outline=(150, 150, 160), width=max(1, int(2 * u)))
    d.rectangle([cx - 30 * u, desk_top - 30 * u, cx + 30 * u, desk_top - 22 * u], fill=accent)
    top = desk_top - 122 * u
    d.rectangle([cx - 5 * u, desk_top - 74 * u, cx + 5 * u, desk_top - 66 * u], fill=(150, 150, 160))
    d.rounded_rectangle([cx - 36 * u, top, cx + 36 * u, desk_top - 74 * u], radius=14 * u, fill=body,
                        outline=(150, 150, 160), width=max(1, int(2 * u)))
    d.rounded_rectangle([cx - 28 * u, top + 8 * u, cx + 28 * u, desk_top - 82 * u], radius=9 * u, fill=(30, 34, 44))
    for ex in (-12, 12):
        d.ellipse([cx + (ex - 6) * u, top + 16 * u, cx + (ex + 6) * u, top + 28 * u], fill=accent)
    d.arc([cx - 10 * u, top + 22 * u, cx + 10 * u, top + 36 * u], 20, 160, fill=accent, width=max(1, int(2 * u)))
    d.line([(cx, top), (cx, top - 14 * u)], fill=(150, 150, 160), width=max(1, int(3 * u)))
    d.ellipse([cx - 5 * u, top - 20 * u, cx + 5 * u, top - 10 * u], fill=accent)


def _draw_background(d: ImageDraw.ImageDraw, rng: random.Random, W: float, H: float, horizon: float) -> list[str]:
    wall = _jitter(rng, rng.choice(WALLS))
    floor = _jitter(rng, rng.choice(FLOORS))
    d.rectangle([0, 0, W, horizon], fill=wall)
    d.rectangle([0, horizon, W, H], fill=floor)
    d.rectangle([0, horizon - 0.012 * H, W, horizon], fill=tuple(int(c * 0.8) for c in wall))
    items = rng.sample(["window", "picture", "shelf", "clock", "door"], 2)
    slots = rng.sample([0.08, 0.30, 0.70, 0.88], 2)
    for item, sx in zip(items, slots):
        x = sx * W
        if item == "window":
            d.rectangle([x - 0.08 * W, 0.08 * H, x + 0.08 * W, 0.34 * H], fill=(250, 250, 250))
            d.rectangle([x - 0.07 * W, 0.095 * H, x + 0.07 * W, 0.325 * H], fill=_jitter(rng, (170, 210, 240)))
            d.line([(x, 0.095 * H), (x, 0.325 * H)], fill=(250, 250, 250), width=max(2, int(0.01 * H)))
        elif item == "picture":
            d.rectangle([x - 0.05 * W, 0.12 * H, x + 0.05 * W, 0.28 * H], fill=(90, 70, 50))
            d.rectangle([x - 0.042 * W, 0.135 * H, x + 0.042 * W, 0.265 * H], fill=_jitter(rng, (120, 170, 200), 40))
            d.polygon([(x - 0.042 * W, 0.265 * H), (x, 0.18 * H), (x + 0.042 * W, 0.265 * H)],
                      fill=_jitter(rng, (90, 140, 80), 30))
        elif item == "shelf":
            d.rectangle([x - 0.07 * W, 0.14 * H, x + 0.07 * W, horizon], fill=_jitter(rng, (140, 100, 60)))
            for k in range(4):
                y = 0.17 * H + k * 0.105 * H
                for j in range(5):
                    bx = x - 0.06 * W + j * 0.024 * W
                    d.rectangle([bx, y, bx + 0.018 * W, y + 0.08 * H], fill=_jitter(rng, rng.choice(SHIRTS), 30))
        elif item == "clock":
            r = 0.05 * H
            d.ellipse([x - r, 0.16 * H - r, x + r, 0.16 * H + r], fill=(250, 250, 250), outline=(40, 40, 40),
                      width=max(1, int(0.008 * H)))
            d.line([(x, 0.16 * H), (x, 0.16 * H - 0.7 * r)], fill=(40, 40, 40), width=max(1, int(0.006 * H)))
            d.line([(x, 0.16 * H), (x + 0.5 * r, 0.16 * H)], fill=(40, 40, 40), width=max(1, int(0.006 * H)))
        elif item == "door":
            d.rectangle([x - 0.055 * W, 0.12 * H, x + 0.055 * W, horizon], fill=_jitter(rng, (170, 130, 90)))
            d.ellipse([x + 0.035 * W, 0.40 * H, x + 0.045 * W, 0.42 * H], fill=(220, 200, 90))
    return items


def _draw_plant(d: ImageDraw.ImageDraw, rng: random.Random, x: float, feet: float, h: float) -> None:
    """A potted plant standing in front of a person of height h: hides the legs and part of the body."""
    pot = (150, 80, 50)
    d.polygon([(x - 0.13 * h, feet - 0.2 * h), (x + 0.13 * h, feet - 0.2 * h), (x + 0.09 * h, feet + 0.01 * h),
               (x - 0.09 * h, feet + 0.01 * h)], fill=_jitter(rng, pot))
    for _ in range(7):
        cx, cy = x + rng.uniform(-0.14, 0.14) * h, feet - rng.uniform(0.25, 0.45) * h
        r = rng.uniform(0.06, 0.1) * h
        d.ellipse([cx - r, cy - r, cx + r, cy + r], fill=_jitter(rng, (50, 120, 50), 25))


def _person_box(p: Person, W: float, H: float) -> list[float]:
    """Where a person (arms, lean and signal marks included) was drawn: [x0, y0, x1, y1] as fractions of the frame."""
    back, front = 0.22 * p.height, (0.45 + 0.4 * p.lean) * p.height
    x0, x1 = (p.x - back, p.x + front) if p.facing > 0 else (p.x - front, p.x + back)
    return [round(max(0.0, x0 / W), 4), round(max(0.0, (p.feet - 1.22 * p.height) / H), 4),
            round(min(1.0, x1 / W), 4), round(min(1.0, (p.feet + 0.03 * p.height) / H), 4)]


def render_scene(rng: random.Random, label: str, side: str, size: tuple[int, int], hard: bool = False,
                 info: dict | None = None) -> Image.Image:
    """The scene; `info`, when given, receives what was drawn (shirt colours, wall items, hard-mode extras, and
    `boxes`: where the people and the robot are, as fractions of the frame)."""
    W0, H0 = size
    ss = 2
    W, H = W0 * ss, H0 * ss
    img = Image.new("RGB", (W, H))
    d = ImageDraw.Draw(img, "RGBA")
    horizon = H * rng.uniform(0.55, 0.6)
    items = _draw_background(d, rng, W, H, horizon)

    b_dir = -1 if side == "left" else 1  # which half person B stands in
    cx = W * (0.5 + rng.uniform(-0.03, 0.03))
    desk_top, desk_bottom = H * 0.60, H * 0.82
    desk_half = W * rng.uniform(0.15, 0.18)
    accent = rng.choice(ACCENTS)
    _draw_robot(d, cx, desk_top, H, accent)
    desk = _jitter(rng, rng.choice(DESKS))
    d.rectangle([cx - desk_half - 0.01 * W, desk_top - 0.025 * H, cx + desk_half + 0.01 * W, desk_top],
                fill=tuple(min(255, int(c * 1.2)) for c in desk))
    d.rectangle([cx - desk_half, desk_top, cx + desk_half, desk_bottom], fill=desk)
    r = 0.035 * H
    d.ellipse([cx - r, 0.70 * H - r, cx + r, 0.70 * H + r], fill=(40, 110, 200))
    d.rectangle([cx - 0.006 * H, 0.69 * H, cx + 0.006 * H, 0.72 * H], fill=(255, 255, 255))
    d.ellipse([cx - 0.006 * H, 0.674 * H, cx + 0.006 * H, 0.686 * H], fill=(255, 255, 255))

    shirts = rng.sample(SHIRTS, 2)
    base_h = H * 0.56
    a = Person(x=cx - b_dir * (desk_half + rng.uniform(-0.02, 0.03) * W), feet=H * rng.uniform(0.94, 0.97),
               height=base_h * rng.uniform(0.95, 1.05), facing=b_dir, shirt=shirts[0], pants=rng.choice(PANTS),
               skin=rng.choice(SKINS), hair=rng.choice(HAIRS), pose="talking")
    if label == "interrupt":
        # close to the desk, full size, leaning in
        bx = cx + b_dir * (desk_half + W * rng.uniform(0.0, 0.04))
        feet, scale, lean = H * rng.uniform(0.93, 0.97), 1.0, 0.35
    else:
        # further back (higher feet, smaller) near the edge of the frame
        bx = W * 0.5 + b_dir * W * rng.uniform(0.36, 0.40)
        feet, scale, lean = H * rng.uniform(0.84, 0.87), 0.8, 0.0
    b = Person(x=bx, feet=feet, height=base_h * scale * rng.uniform(0.95, 1.05), facing=-b_dir, shirt=shirts[1],
               pants=rng.choice(PANTS), skin=rng.choice(SKINS), hair=rng.choice(HAIRS), pose=label, lean=lean)
    people, extra = [a, b], {}
    if hard:
        b.height *= rng.uniform(0.7, 0.85)
        c = Person(x=W * 0.5 - b_dir * W * rng.uniform(0.38, 0.43), feet=H * rng.uniform(0.82, 0.86),
                   height=base_h * 0.75 * rng.uniform(0.9, 1.05), facing=b_dir,
                   shirt=rng.choice([s for s in SHIRTS if s not in shirts]), pants=rng.choice(PANTS),
                   skin=rng.choice(SKINS), hair=rng.choice(HAIRS), pose=rng.choice(BYSTANDER_POSES))
        people.append(c)
        extra = dict(bystander=c.pose, bystander_shirt=SHIRT_NAMES[SHIRTS.index(c.shirt)])

    for p in sorted(people, key=lambda p: p.feet):
        _draw_person(d, p)
    if hard:
        extra["occluded"] = rng.random() < 0.6
        if extra["occluded"]:
            _draw_plant(d, rng, b.x + rng.uniform(-0.08, 0.08) * b.height, b.feet, b.height)
    # speech bubble between the visitor and the robot
    sx, sy = (a.x + cx) / 2 + b_dir * 0.01 * W, a.feet - a.height * 1.02
    bw, bh = 0.05 * W, 0.045 * H
    d.ellipse([sx - bw, sy - bh, sx + bw, sy + bh], fill=(255, 255, 255), outline=(90, 90, 90), width=2)
    for k in (-1, 0, 1):
        rr = 0.008 * H
        d.ellipse([sx + k * 0.025 * W - rr, sy - rr, sx + k * 0.025 * W + rr, sy + rr], fill=(90, 90, 90))
    if info is not None:
        boxes = {"visitor": _person_box(a, W, H), "person": _person_box(b, W, H),
                 "robot": [round((cx - 36 * H / 360) / W, 4), round((desk_top - 142 * H / 360) / H, 4),
                           round((cx + 36 * H / 360) / W, 4), round(desk_top / H, 4)]}
        if hard:
            boxes["bystander"] = _person_box(c, W, H)
        info.update(boxes=boxes, label=label, side=side, visitor_shirt=SHIRT_NAMES[SHIRTS.index(shirts[0])],
                    person_shirt=SHIRT_NAMES[SHIRTS.index(shirts[1])], wall=list(items),
                    robot_accent=ACCENT_NAMES[ACCENTS.index(accent)], **extra)
    img = img.reduce(ss)
    if hard:
        img = ImageEnhance.Contrast(img).enhance(rng.uniform(0.45, 0.7))
    return img


def make_sample(i: int, seed: int, size: tuple[int, int] = (640, 360), hard: bool = False) -> Sample:
    rng = random.Random(f"edgevr-synth{'-hard' if hard else ''}:{seed}:{i}")
    label = BEHAVIOURS[i % len(BEHAVIOURS)]
    side = rng.choice(SIDES)
    options, answer = build_mcq(rng, label, side)
    question = rng.choice(QUESTIONS)
    info = {}
    image = render_scene(rng, label, side, size, hard=hard, info=info)
    return Sample(id=f"{'h' if hard else 's'}{seed}_{i:06d}", image=image, question=question, options=options,
                  answer=answer, answer_text=options[answer], label=label, side=side, info=info)


# --- the people split ---------------------------------------------------------------------------------------
# The people split: scenes where the question decides what to look at.
#
# A robot stands behind an information desk. Two or three people stand in front of it, each in a slot (left,
# middle, right), each with a different behaviour (edgevr.synth.BEHAVIOURS) and a different shirt. The question
# names one of them, by slot ("the person on the left") or by shirt ("the person in the red shirt"), as the paper's
# two MCQs per event do; the options are the named person's behaviour and the other people's behaviours (the
# distractors a model that ignores the question would pick), filled up to four with behaviours nobody shows, all
# phrased about the named person. People are drawn large (about 0.4-0.5 of the frame height) so that every cue
# covers a few vision patches; the phone (interact_while_waiting) and the raised hand (calm_signal) stay small on
# purpose. Rendering is supersampled 2x and depends only on (seed, index): the same seed gives identical PNGs.
#
# Each sample's `info` says where every person was drawn (`people`: slot, shirt, behaviour, box as fractions of the
# frame), so per-person supervision can target each person's own image tokens.
SLOTS = ("left", "middle", "right")
REFERENTS = ("slot", "shirt")
PEOPLE_QUESTIONS = (
    "The robot at the information desk sees several people. What is {who} doing?",
    "Several people are near the robot's desk. How is {who} behaving?",
    "A robot at a reception desk watches the people in front of it. What is {who} doing?",
)


@dataclass
class PeopleSample(MCQSample):
    who: str  # how the question names them: "the person on the left", "the person in the red shirt"
    referent: str  # slot or shirt
    info: dict = field(default_factory=dict)

    def row(self, image_path: str) -> dict:
        return super().row(image_path) | {"who": self.who, "referent": self.referent, "people": self.info["people"],
                                          "asked": self.info["asked"]}


def who_phrase(person: dict, referent: str) -> str:
    if referent == "slot":
        return "the person in the middle" if person["slot"] == "middle" else f"the person on the {person['slot']}"
    return f"the person in the {person['shirt']} shirt"


def caption(behaviour: str, who: str, rng: random.Random) -> str:
    """One of the behaviour's captions (edgevr.synth.CAPTIONS), about `who` instead of "the person on the side"."""
    text = rng.choice(CAPTIONS[behaviour]).replace("The person on the {side}", who[0].upper() + who[1:])
    return text.replace("{side}", "side")


def build_options(rng: random.Random, people: list[dict], asked: int, who: str) -> tuple[list[str], int]:
    """The asked person's behaviour, every other person's (the distractors), then unshown ones, shuffled."""
    mine = people[asked]["behaviour"]
    others = [p["behaviour"] for i, p in enumerate(people) if i != asked]
    unshown = [b for b in BEHAVIOURS if b != mine and b not in others]
    chosen = [mine] + others + rng.sample(unshown, 3 - len(others))
    order = list(range(4))
    rng.shuffle(order)
    return [caption(chosen[k], who, rng) for k in order], order.index(0)


def render_people(rng: random.Random, people: list[dict], size: tuple[int, int]) -> tuple[Image.Image, list]:
    """The scene with `people` (slot, behaviour, shirt colour index); returns the image and each person's box."""
    W0, H0 = size
    ss = 2
    W, H = W0 * ss, H0 * ss
    img = Image.new("RGB", (W, H))
    d = ImageDraw.Draw(img, "RGBA")
    _draw_background(d, rng, W, H, H * rng.uniform(0.5, 0.55))
    cx = W * (0.5 + rng.uniform(-0.02, 0.02))
    desk_top, desk_bottom = H * 0.50, H * 0.66
    desk_half = W * rng.uniform(0.12, 0.14)
    _draw_robot(d, cx, desk_top, H * 0.8, rng.choice(ACCENTS))
    desk = _jitter(rng, rng.choice(DESKS))
    d.rectangle([cx - desk_half, desk_top, cx + desk_half, desk_bottom], fill=desk)
    drawn = []
    centre = {"left": 0.2, "middle": 0.5, "right": 0.8}
    middle = any(p["slot"] == "middle" for p in people)
    for p in people:
        x = W * (centre[p["slot"]] + rng.uniform(-0.03, 0.03))
        facing = 1 if x < cx else -1
        lean, height = 0.0, H * rng.uniform(0.42, 0.48)
        if p["behaviour"] == "interrupt":  # leaning in; up at the desk's edge when nobody stands in between
            lean = 0.35
            if p["slot"] != "middle" and not middle:
                x = cx - facing * (desk_half + W * rng.uniform(0.0, 0.03))
        drawn.append(Person(x=x, feet=H * rng.uniform(0.92, 0.97), height=height, facing=facing,
                            shirt=SHIRTS[p["shirt_index"]], pants=rng.choice(PANTS), skin=rng.choice(SKINS),
                            hair=rng.choice(HAIRS), pose=p["behaviour"], lean=lean))
    for person in sorted(drawn, key=lambda q: q.feet):
        _draw_person(d, person)
    return img.reduce(ss), [_person_box(q, W, H) for q in drawn]


def make_people_sample(i: int, seed: int, size: tuple[int, int] = (320, 180)) -> PeopleSample:
    """Sample i of the people split: the named person's behaviour cycles through BEHAVIOURS; the rest (how many
    people, their slots, behaviours and shirts, which one is named and how) comes from the seed."""
    rng = random.Random(f"edgevr-people:{seed}:{i}")
    n = rng.choice((2, 3))
    slots = sorted(rng.sample(SLOTS, n), key=SLOTS.index)
    asked = rng.randrange(n)
    label = BEHAVIOURS[i % len(BEHAVIOURS)]
    behaviours = [label if k == asked else None for k in range(n)]
    rest = rng.sample([b for b in BEHAVIOURS if b != label], n - 1)
    behaviours = [b if b is not None else rest.pop() for b in behaviours]
    shirts = rng.sample(range(len(SHIRTS)), n)
    people = [dict(slot=s, behaviour=b, shirt_index=c, shirt=SHIRT_NAMES[c]) for s, b, c in zip(slots, behaviours,
                                                                                                 shirts)]
    referent = rng.choice(REFERENTS)
    who = who_phrase(people[asked], referent)
    options, answer = build_options(rng, people, asked, who)
    question = rng.choice(PEOPLE_QUESTIONS).format(who=who)
    image, boxes = render_people(rng, people, size)
    for p, box in zip(people, boxes):
        p["box"] = box
        del p["shirt_index"]
    info = dict(people=people, asked=asked)
    return PeopleSample(id=f"p{seed}_{i:06d}", image=image, question=question, options=options, answer=answer,
                        answer_text=options[answer], label=label, who=who, referent=referent, info=info)


def generate_people(n: int, seed: int, size: tuple[int, int] = (320, 180)) -> list[PeopleSample]:
    size = _check_size(size)
    if n < 0:
        raise EdgevrError(f"synth: n must be >= 0, got {n}")
    return [make_people_sample(i, seed, size) for i in range(n)]


def _check_size(size) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in size)
    except (TypeError, ValueError):
        raise EdgevrError(f"synth: size must be (width, height), got {size!r}") from None
    if w < 32 or h < 18:
        raise EdgevrError(f"synth: image size {w}x{h} is too small (minimum 32x18)")
    return w, h


def generate(n: int, seed: int, size: tuple[int, int] = (640, 360), hard: bool = False) -> list[Sample]:
    """n samples; behaviours cycle through BEHAVIOURS, everything else comes from the seed."""
    size = _check_size(size)
    if n < 0:
        raise EdgevrError(f"synth: n must be >= 0, got {n}")
    return [make_sample(i, seed, size, hard) for i in range(n)]


def split_indices(n: int, seed: int, splits=(0.8, 0.1, 0.1)) -> dict[str, list[int]]:
    if len(splits) != 3 or any(s < 0 for s in splits) or abs(sum(splits) - 1.0) > 1e-6:
        raise EdgevrError(f"synth: splits must be three non-negative fractions summing to 1, got {tuple(splits)}")
    order = list(range(n))
    random.Random(f"edgevr-split:{seed}").shuffle(order)
    n_train = round(n * splits[0])
    n_val = min(n - n_train, round(n * splits[1]))
    return {"train": sorted(order[:n_train]), "val": sorted(order[n_train:n_train + n_val]),
            "test": sorted(order[n_train + n_val:])}


def write_dataset(out_dir, n: int, seed: int, splits=(0.8, 0.1, 0.1), size: tuple[int, int] = (640, 360),
                  progress: bool = False, hard: bool = False, people: bool = False) -> dict[str, int]:
    """Writes train/val/test.jsonl (intentions rows) and images/*.png; returns rows per split."""
    size = _check_size(size)
    if hard and people:
        raise EdgevrError("synth: --hard and --people are different splits; pick one")
    if n < 1:
        raise EdgevrError(f"synth: n must be >= 1, got {n}")
    parts = split_indices(n, seed, splits)
    split_of = {i: name for name, idx in parts.items() for i in idx}
    out = Path(out_dir)
    try:
        (out / "images").mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise EdgevrError(f"synth: cannot create {out / 'images'}: {e.strerror}") from None
    rows = {name: [] for name in parts}
    indices = range(n)
    if progress:
        from tqdm import tqdm

        indices = tqdm(indices, desc="synth", unit="img")
    for i in indices:
        s = make_people_sample(i, seed, size) if people else make_sample(i, seed, size, hard)
        rel = f"images/{s.id}.png"
        s.image.save(out / rel, format="PNG")
        rows[split_of[i]].append(s.row(rel))
    for name, split_rows in rows.items():
        with open(out / f"{name}.jsonl", "w", encoding="utf-8") as fh:
            for row in split_rows:
                fh.write(json.dumps(row, ensure_ascii=False) + "\n")
    return {name: len(r) for name, r in rows.items()}


def add_parser(subparsers) -> argparse.ArgumentParser:
    data = subparsers.add_parser("data", help="dataset tools")
    sub = data.add_subparsers(dest="data_command", required=True)
    synth = sub.add_parser("synth", help="write a synthetic social-scene intention dataset")
    synth.add_argument("--out", required=True, type=out_dir, help="output directory")
    synth.add_argument("--n", type=POSITIVE_INT, default=1000, help="number of images (default 1000)")
    synth.add_argument("--seed", type=SEED, default=0)
    synth.add_argument("--size", type=size_type, default=(640, 360), help="WIDTHxHEIGHT (default 640x360)")
    synth.add_argument("--hard", action="store_true", help="the harder split: smaller, partly hidden person, a "
                       "busy bystander, lower contrast (its own random stream)")
    synth.add_argument("--people", action="store_true", help="the people split: two or three people, the "
                       "question names one (by place or shirt), the others' behaviours are the distractors")
    synth.set_defaults(func=main_data)
    data.set_defaults(func=main_data)
    return data


def main_data(args) -> int:
    if getattr(args, "data_command", None) != "synth":
        raise EdgevrError(f"data: unknown subcommand {getattr(args, 'data_command', None)!r}")
    counts = write_dataset(args.out, args.n, args.seed, size=args.size, progress=True,
                           hard=getattr(args, "hard", False), people=getattr(args, "people", False))
    print(f"wrote {sum(counts.values())} images to {args.out}: " + ", ".join(f"{k}={v}" for k, v in counts.items()))
    return 0
