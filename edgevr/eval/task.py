"""What every evaluation task provides (the Task protocol) and the per-sample helpers they share."""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, fields, is_dataclass
from pathlib import Path
from typing import Protocol

from edgevr.errors import EdgevrError
from edgevr.eval.config import EvalConfig
from edgevr.files import sha256_file


@dataclass
class Item:
    id: str  # the record id: "line N" of the data file, or the episode id
    data: object  # the task's record: IntentionRecord, MementosRecord or navsim Episode


class BadSample(Exception):
    """A sample that cannot be run (e.g. an image that does not decode): an error, or a counted skip."""


@dataclass
class Context:
    cfg: EvalConfig
    engine: object
    judge: object = None  # mementos
    sim: object = None  # navigation
    constraint: object = None  # navigation: the action schema (edgevr.constraint), None for --free-text


class Task(Protocol):
    name: str
    unit: str  # what one record is, for the progress bar: "sample" or "episode"

    def check(self, cfg: EvalConfig) -> None:
        """Raise EdgevrError for settings this task cannot run."""

    def items(self, cfg: EvalConfig, out: Path) -> tuple[list[Item], int]:
        """(the items to run, rows skipped by the reader); synthetic data is written under out/data."""

    def setup(self, ctx: Context, judge=None) -> None:
        """Fill ctx with what run needs besides the engine (judge: a judge that replaces the configured one)."""

    def run(self, ctx: Context, item: Item) -> dict:
        """One record (JSON-safe, with "id"); raise BadSample for a sample that cannot be run."""

    def summarize(self, cfg: EvalConfig, good: list[dict]) -> dict:
        """The task's metrics over its good records (the headline one under constants.TASK_METRICS[name])."""

    def describe(self, s: dict) -> str:
        """What the one-line summary shows besides n and the headline metric."""


POSITIONAL = {"source_line", "id"}  # where an item sits in its file, not what it is


def _content(v):
    if isinstance(v, Path):  # an image: its bytes
        return {"sha256": sha256_file(v)} if v.is_file() else {"missing": str(v)}
    if is_dataclass(v):
        return {f.name: _content(getattr(v, f.name)) for f in fields(v) if f.name not in POSITIONAL}
    if isinstance(v, (list, tuple)):
        return [_content(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _content(x) for k, x in v.items()}
    return v


def content_key(data) -> str:
    """A digest of an item's content: its images' bytes and every other field (prompt, options, target, goal ...),
    not its position in the data file."""
    text = json.dumps(_content(data), sort_keys=True, ensure_ascii=False, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def item_keys(items: list[Item]) -> list[str]:
    """content_key of each item; the k-th repeat of the same content gets "#k" so every key is unique."""
    seen: dict[str, int] = {}
    out = []
    for it in items:
        k = content_key(it.data)
        seen[k] = seen.get(k, 0) + 1
        out.append(k if seen[k] == 1 else f"{k}#{seen[k]}")
    return out


def line_id(source_line: str) -> str:
    return "line " + source_line.rsplit(":", 1)[1]


def mean(xs):
    xs = list(xs)
    return sum(xs) / len(xs) if xs else None


def timed_answer(ctx: Context, image, prompt: str, constraint=None,
                 pass1_prompt: str | None = None) -> tuple[object, float]:
    t = time.perf_counter()
    kw = ({} if constraint is None else {"constraint": constraint}) | (
        {} if pass1_prompt is None else {"pass1_prompts": [pass1_prompt]})
    res = ctx.engine.answer(image, prompt, mode=ctx.cfg.mode, tau=ctx.cfg.tau, max_new_tokens=ctx.cfg.max_new_tokens,
                            **kw)
    return res, (time.perf_counter() - t) * 1e3


def result_fields(res, ms: float) -> dict:
    return {"skipped_pass2": res.skipped_pass2, "first_token_prob": res.first_token_prob,
            "latency_ms": round(ms, 3)}


def per_sample_latency(good: list[dict]) -> dict:
    return {"mean_latency_ms": mean(r["latency_ms"] for r in good),
            "pass2_skipped": sum(bool(r.get("skipped_pass2")) for r in good)}


def sample_image(path, where: str):
    from edgevr.datasets import load_image

    try:
        return load_image(path)
    except EdgevrError as e:
        raise BadSample(f"{where}: {e}") from None
