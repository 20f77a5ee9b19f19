"""How a run is measured: the per-step log (OUT/metrics.jsonl), the validation loss and the MCQ accuracy."""

from __future__ import annotations

import json
from contextlib import contextmanager
from pathlib import Path

import torch

from edgevr.train.data import Examples


def read_metrics(path: Path) -> list[dict]:
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]


def append_metrics(path: Path, row: dict) -> None:
    with open(path, "a") as fh:
        fh.write(json.dumps(row) + "\n")


def truncate_metrics(path: Path, step: int) -> None:
    """Drops the rows after `step` (written after the checkpoint a resumed run starts from)."""
    if path.is_file():
        keep = [line for line in path.read_text().splitlines() if line.strip() and json.loads(line)["step"] <= step]
        path.write_text("".join(line + "\n" for line in keep))


@contextmanager
def eval_mode(bb, reasoner):
    """Backbone and reasoner in eval mode inside the block, back to their modes after it."""
    was = (bb.model.training, reasoner.training if reasoner is not None else False)
    bb.model.eval()
    if reasoner is not None:
        reasoner.eval()
    try:
        yield
    finally:
        bb.model.train(was[0])
        if reasoner is not None:
            reasoner.train(was[1])


@torch.no_grad()
def row_losses(bb, reasoner, ex: Examples, batch_size: int = 4, plain: bool = False, max_batches: int = 0,
               amp=None, final_lora: bool = False) -> tuple[list[float], list[int]]:
    """Per row of `ex`: the summed answer-token cross-entropy of the loop (or the plain model, plain=True; with
    final_lora=True the plain+adapter control's, its LoRA on) and its answer-token count (for paired comparisons
    of two reasoners on the same rows)."""
    from edgevr.loop import two_pass_loss

    sums, counts = [], []
    with eval_mode(bb, reasoner):
        for b, s in enumerate(range(0, len(ex), batch_size)):
            if max_batches and b >= max_batches:
                break
            idx = list(range(s, min(s + batch_size, len(ex))))
            images, plans, answers = ex.batch(idx, plain=plain)
            with amp or torch.autocast("cpu", enabled=False):
                loss, _ = two_pass_loss(bb, reasoner, images, plans, answers, reduction="none", final_lora=final_lora)
            sums += loss.view(len(idx), -1).sum(1).tolist()
            counts += [len(a) for a in answers]
    return sums, counts


def eval_loss(bb, reasoner, ex: Examples, batch_size: int = 4, plain: bool = False, max_batches: int = 0,
              amp=None, final_lora: bool = False) -> float:
    """Mean answer-token cross-entropy of the loop (or the plain model, plain=True) over `ex` (row_losses)."""
    sums, counts = row_losses(bb, reasoner, ex, batch_size, plain, max_batches, amp, final_lora)
    return sum(sums) / max(sum(counts), 1)


def mcq_accuracy(bb, reasoner, path: str, limit: int, image_height: int, mode: str = "loop",
                 order: str = "image_first", max_new_tokens: int = 16, pass2_layout: str = "user_turn") -> float:
    """Greedy answers of the engine on intentions rows, read with answers.parse_choice."""
    from edgevr.answers import parse_choice
    from edgevr.datasets import load_image, read_intentions, resize_to_height
    from edgevr.engine import EngineSpec, open_engine
    from edgevr.synth import format_mcq

    rows = read_intentions(path).records[:limit]
    hits = 0
    with eval_mode(bb, reasoner):
        eng = open_engine(EngineSpec(reasoner=None, order=order, pass2_layout=pass2_layout), bb=bb,
                          reasoner=reasoner)
        for r in rows:
            img = load_image(r.image_path)
            img = resize_to_height(img, image_height) if image_height else img
            res = eng.answer(img, format_mcq(r.question, r.options), mode=mode, max_new_tokens=max_new_tokens)
            hits += parse_choice(res.answer, r.options) == r.answer
    return hits / max(len(rows), 1)
