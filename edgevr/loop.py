"""The two-pass loop's steps, shared by the reference path, the fast runtime, the trainer and the exporter,
and the reference (naive) loop itself: two full passes through the transformers model."""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass, field

import torch

from edgevr.errors import EdgevrError
from edgevr.sequence import ORIGINAL, REENCODED, Plan, build_plan

MODES = ("baseline", "naive", "loop", "adaptive")


@dataclass
class Result:
    tokens: list[int]
    answer: str
    mode: str
    timings_ms: dict = field(default_factory=dict)
    skipped_pass2: bool = False
    first_token_prob: float | None = None


class Stopwatch:
    def __init__(self):
        self.ms: dict[str, float] = {}

    @contextmanager
    def __call__(self, stage: str):
        t = time.perf_counter()
        yield
        self.ms[stage] = self.ms.get(stage, 0.0) + (time.perf_counter() - t) * 1e3


def image_states(bb, hidden: torch.Tensor, ids: torch.Tensor, image_index: int = 0) -> torch.Tensor:
    """Final-layer states at the tokens of the image_index-th image span of one sequence: (n_tokens, d)."""
    is_img = ids == bb.image_token_id
    block = torch.cumsum((is_img & ~torch.nn.functional.pad(is_img, (1, 0))[:-1]).long(), 0)
    return hidden[is_img & (block == image_index + 1)]


def hint_fn(bb, reasoner, z: torch.Tensor, image, n_before: int = 0):
    """The patch-embedding transform that adds r(z) to one image's patches; patches of images before it
    in the same encoder call (n_before of them) pass through."""
    pt, ps = bb.patch_map(image)

    def fn(pe: torch.Tensor) -> torch.Tensor:
        hinted = reasoner.add_hint(z, pe[n_before:n_before + image.n_patches], pt, ps)
        return torch.cat([pe[:n_before], hinted, pe[n_before + image.n_patches:]])

    return fn


def reencode(bb, reasoner, image, z: torch.Tensor) -> torch.Tensor:
    """H_v' = f_VE(x_v + r(z)): the image re-encoded with the hint at its patch embeddings."""
    with bb.hinted(hint_fn(bb, reasoner, z, image)):
        return bb.encode([image])


def prepare(bb, image, prompt: str, order: str, ablation: str | None, baseline: bool):
    img = bb.preprocess(image)
    return img, build_plan(bb, prompt, img, order=order, ablation=ablation, baseline=baseline)


def decode(bb, tokens: list[int]) -> str:
    return bb.tokenizer.decode(tokens, skip_special_tokens=True).strip()


def _generate(bb, ids: torch.Tensor, images, max_new_tokens: int) -> list[int]:
    out = bb.model.generate(**bb.hf_inputs(ids, images), max_new_tokens=max_new_tokens, do_sample=False,
                            num_beams=1, temperature=None, top_p=None, top_k=None)
    return out[0, ids.shape[1]:].tolist()


@torch.no_grad()
def run_naive(bb, reasoner, image, plan: Plan, max_new_tokens: int = 16) -> Result:
    """The oracle: pass 1 is a full forward of the transformers model; pass 2 re-runs everything (both
    images through the encoder, the whole sequence through the LLM) with transformers' own generate."""
    sw = Stopwatch()
    ids1 = torch.tensor([plan.pass1_ids])
    if plan.pass2_ids is None:
        with sw("generate"), bb.lora(True):
            tokens = _generate(bb, ids1, [image], max_new_tokens)
        return Result(tokens, decode(bb, tokens), "baseline", sw.ms)
    z = None
    if plan.needs_reasoner:
        if reasoner is None:
            raise EdgevrError("this mode needs a reasoner: pass --reasoner DIR or random:SEED")
        with sw("pass1"), bb.lora(True):
            out = bb.model(**bb.hf_inputs(ids1, [image]), output_hidden_states=True, return_dict=True)
            z = image_states(bb, out.hidden_states[-1][0], ids1[0])
    ids2 = torch.tensor([plan.pass2_ids])
    images = [image] * len(plan.pass2_images)
    n_before = image.n_patches * plan.pass2_images.index(REENCODED) if REENCODED in plan.pass2_images else 0
    with sw("pass2"), bb.lora(False):
        if z is None:
            tokens = _generate(bb, ids2, images, max_new_tokens)
        else:
            with bb.hinted(hint_fn(bb, reasoner, z, image, n_before)):
                tokens = _generate(bb, ids2, images, max_new_tokens)
    return Result(tokens, decode(bb, tokens), "naive", sw.ms)


def pass2_image_embeds(plan: Plan, original: torch.Tensor, reencoded: torch.Tensor | None) -> torch.Tensor:
    """The image embeddings of pass 2's spans, in order."""
    parts = {ORIGINAL: original, REENCODED: reencoded}
    return torch.cat([parts[k] for k in plan.pass2_images])
