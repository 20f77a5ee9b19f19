"""mementos: a sequence of frames -> an open description, scored 1-5 by a judge (`--judge-model`: a local model
run through edgevr, or `rules`: edgevr.judge.RuleJudge, deterministic rules for synthetic-order references, not an
LLM judge; `--judge-url`: an OpenAI-compatible server) and always by a deterministic text overlap
(ROUGE-L F1, labelled as not the paper's metric). The frames are composed into one grid image, or with --frames
multi given as one k-image prompt.

Data: a JSONL file; `synthetic` (navsim motion programs, edgevr.eval.synthetic); `synthetic-order` (a person
approaches then waves, waves then walks away, ...: descriptions that need the frame order, edgevr.synth_seq)."""

from __future__ import annotations

import math
import os
from pathlib import Path

from edgevr.answers import parse_judge_score
from edgevr.errors import EdgevrError
from edgevr.eval.config import EvalConfig
from edgevr.eval.synthetic import synthetic_mementos
from edgevr.eval.task import (BadSample, Context, Item, line_id, mean, per_sample_latency, result_fields, sample_image,
                              timed_answer)
from edgevr.judge import OVERLAP_METRIC, RULES_JUDGE, HttpJudge, LocalJudge, RuleJudge, overlap_score

PROMPT = ("These are {n} frames from a robot's camera, in order from left to right and top to bottom. "
          "Describe what happens in the sequence.")
MULTI_PROMPT = "These are {n} frames from a robot's camera, in order. Describe what happens in the sequence."


def subsample(items: list, n: int | None) -> list:
    """At most n of items, evenly spaced, the first and the last kept."""
    if n is None or len(items) <= n:
        return list(items)
    if n == 1:
        return [items[-1]]
    return [items[round(i * (len(items) - 1) / (n - 1))] for i in range(n)]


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


def load_judge(cfg: EvalConfig):
    if cfg.judge_model == RULES_JUDGE:
        return RuleJudge()
    if cfg.judge_model:
        return LocalJudge.load(cfg.judge_model, dtype=cfg.dtype)
    if cfg.judge_url:
        return HttpJudge(cfg.judge_url, cfg.judge_name, api_key=os.environ.get("EDGEVR_JUDGE_API_KEY"))
    return None


def judge_label(cfg: EvalConfig) -> str | None:
    if cfg.judge_model == RULES_JUDGE:
        return "rules: synth_seq event order (edgevr.judge.RuleJudge, not an LLM judge)"
    if cfg.judge_model:
        return f"local:{cfg.judge_model}"
    if cfg.judge_url:
        return f"http:{cfg.judge_url} ({cfg.judge_name})"
    return None


class Mementos:
    name = "mementos"
    unit = "sample"
    synthetic_n = 100  # sequences
    size = (320, 240)

    def check(self, cfg: EvalConfig) -> None:
        if cfg.max_frames is not None and (cfg.frames != "multi" or cfg.max_frames < 1):
            raise EdgevrError("--max-frames N (N >= 1) goes with --frames multi")
        if cfg.judge_model and cfg.judge_url:
            raise EdgevrError("pass one judge: --judge-model or --judge-url")

    def items(self, cfg: EvalConfig, out: Path) -> tuple[list[Item], int]:
        from edgevr.datasets import read_mementos

        path, n = cfg.data, cfg.synthetic_n or self.synthetic_n
        if cfg.data == "synthetic":
            path = synthetic_mementos(out / "data", n, cfg.data_seed, cfg.size or self.size, cfg.limit)
        elif cfg.data == "synthetic-order":
            from edgevr.synth_seq import write_sequences

            path = write_sequences(out / "data", n if cfg.limit is None else min(n, cfg.limit), cfg.data_seed,
                                   cfg.size or self.size)
        loaded = read_mementos(path, skip_bad=cfg.skip_bad)
        return [Item(line_id(r.source_line), r) for r in loaded], loaded.skipped

    def setup(self, ctx: Context, judge=None) -> None:
        ctx.judge = judge if judge is not None else load_judge(ctx.cfg)

    def run(self, ctx: Context, item: Item) -> dict:
        r = item.data
        if ctx.cfg.frames == "multi":
            if len(r.image_paths) < 2:
                raise BadSample(f"{r.source_line}: --frames multi needs a sequence, this row has one frame")
            paths = subsample(r.image_paths, ctx.cfg.max_frames)
            image, prompt = [sample_image(p, r.source_line) for p in paths], MULTI_PROMPT.format(n=len(paths))
        else:
            image = compose_grid([sample_image(p, r.source_line) for p in r.image_paths])
            prompt = PROMPT.format(n=len(r.image_paths))
        res, ms = timed_answer(ctx, image, prompt)
        rec = {"id": item.id, "source": r.source_line, "images": [str(p) for p in r.image_paths], "prompt": prompt,
               "raw": res.answer, "label": r.description, "overlap": overlap_score(res.answer, r.description),
               "judge_reply": None, "judge_score": None, **result_fields(res, ms)}
        if ctx.judge is not None:
            rec["judge_reply"] = ctx.judge.reply(res.answer, r.description)
            rec["judge_score"] = parse_judge_score(rec["judge_reply"])
        return rec

    def summarize(self, cfg: EvalConfig, good: list[dict]) -> dict:
        scores = [r["judge_score"] for r in good if r["judge_score"] is not None]
        return {"judge": judge_label(cfg), "mean_judge_score": mean(scores), "judge_scored": len(scores),
                "judge_unparsed": len(good) - len(scores) if cfg.judge_model or cfg.judge_url else 0,
                "mean_overlap": mean(r["overlap"] for r in good), "overlap_metric": OVERLAP_METRIC,
                **per_sample_latency(good)}

    def describe(self, s: dict) -> str:
        return f"mean_overlap={s['mean_overlap']:.4f} (text overlap, not the paper's metric)"


TASK = Mementos()
