"""intentions: 4-option multiple choice over a social scene. Accuracy; unparsed replies are counted apart;
per-behaviour accuracy when rows carry a `label`. --letter-choice constrains each answer to one of its options'
letters (edgevr.constraint's choice): the letter the model picks without writing its own words first."""

from __future__ import annotations

from pathlib import Path

from edgevr.answers import parse_choice
from edgevr.errors import EdgevrError
from edgevr.eval.config import EvalConfig
from edgevr.eval.synthetic import synthetic_intentions
from edgevr.eval.task import BadSample, Context, Item, line_id, per_sample_latency, result_fields, sample_image, timed_answer
from edgevr.synth import format_mcq


class Intentions:
    name = "intentions"
    unit = "sample"
    synthetic_n = 1000  # scenes generated; the test split (10%) is evaluated
    size = (640, 360)

    def check(self, cfg: EvalConfig) -> None:
        if cfg.mismatched_question and (cfg.mode != "loop" or not cfg.uses_reasoner or cfg.ablation == "self_hint"):
            raise EdgevrError("--mismatched-question is a control of the loop's hint: it needs --mode loop and a "
                              "hint from pass 1 (no duplicate_image or self_hint ablation)")

    def items(self, cfg: EvalConfig, out: Path) -> tuple[list[Item], int]:
        from edgevr.datasets import read_intentions

        path = cfg.data
        if cfg.data == "synthetic":
            path = synthetic_intentions(out / "data", cfg.synthetic_n or self.synthetic_n, cfg.data_seed,
                                        cfg.size or self.size, cfg.limit)
        loaded = read_intentions(path, skip_bad=cfg.skip_bad)
        return [Item(line_id(r.source_line), r) for r in loaded], loaded.skipped

    def setup(self, ctx: Context, judge=None) -> None:
        ctx.constraint = None
        if ctx.cfg.letter_choice:
            from edgevr.constraint import Constraint

            ctx.constraint = Constraint.choice(["A", "B", "C", "D"])  # read_intentions takes 4-option rows

    def run(self, ctx: Context, item: Item) -> dict:
        r = item.data
        image = sample_image(r.image_path, r.source_line)
        prompt = format_mcq(r.question, r.options)
        first = mismatched_prompt(r) if ctx.cfg.mismatched_question else None
        res, ms = timed_answer(ctx, image, prompt, ctx.constraint, pass1_prompt=first)
        parsed = parse_choice(res.answer, r.options)
        return {"id": item.id, "source": r.source_line, "image": str(r.image_path), "prompt": prompt,
                "raw": res.answer, "parsed": parsed, "parsed_letter": None if parsed is None else chr(65 + parsed),
                "answer": r.answer, "correct": parsed == r.answer, "label": r.label, **result_fields(res, ms),
                **({"pass1_prompt": first} if first is not None else {})}

    def summarize(self, cfg: EvalConfig, good: list[dict]) -> dict:
        s = {"correct": sum(r["correct"] for r in good)}
        s["accuracy"] = s["correct"] / len(good) if good else None
        s["unparsed"] = sum(r["parsed"] is None for r in good)
        s["letter_choice"] = cfg.letter_choice
        labels = sorted({r["label"] for r in good if r.get("label")})
        if labels:
            s["per_label"] = {}
            for lab in labels:
                mine = [r for r in good if r.get("label") == lab]
                s["per_label"][lab] = {"n": len(mine), "accuracy": sum(r["correct"] for r in mine) / len(mine),
                                       "unparsed": sum(r["parsed"] is None for r in mine)}
        return s | per_sample_latency(good)

    def describe(self, s: dict) -> str:
        return f"unparsed={s['unparsed']}"


def mismatched_prompt(r) -> str:
    """The question and options about the next other person of the scene (by the same referent: side or shirt):
    what pass 1 reads in the mismatched-question control."""
    if r.who is None or not r.others:
        raise BadSample(f"{r.source_line}: --mismatched-question needs people-split rows (who, people, asked)")
    other = r.others[0]

    def swap(text: str) -> str:
        return text.replace(r.who, other).replace(r.who[0].upper() + r.who[1:], other[0].upper() + other[1:])

    return format_mcq(swap(r.question), [swap(o) for o in r.options])


TASK = Intentions()
