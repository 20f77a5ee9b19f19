"""The two-pass loop's torch steps, shared by the torch backend, the trainer and the exporter's gate, and the
reference (naive) loop itself: two full passes through the transformers model."""

from __future__ import annotations

import numpy as np
import torch
from transformers import LogitsProcessor

from edgevr import index
from edgevr.errors import EdgevrError
from edgevr.result import Result, Stopwatch  # noqa: F401  (Result is re-exported)
from edgevr.sequence import MODES, ORIGINAL, REENCODED, Plan, build_plan, frames  # noqa: F401


def image_states(bb, hidden: torch.Tensor, ids, image_index: int = 0) -> torch.Tensor:
    """Final-layer states at the tokens of the image_index-th image span of one sequence: (n_tokens, d)."""
    rows = index.span_rows(np.asarray(torch.as_tensor(ids).cpu()), bb.image_token_id, image_index)
    return hidden[torch.from_numpy(rows).to(hidden.device)]


def hint_fn(bb, reasoner, hints: list, stats: dict | None = None):
    """The patch-embedding transform of one encoder call that adds r(z) to the patches of each hinted image:
    hints = [(image, z, n_before)], n_before the patches of the images before it in the call; every other
    patch passes through. `stats` gets the first hint's mean hint/patch norms (and their ratio as a tensor, with
    its gradient)."""
    todo = sorted(((im, z, n0, *(t.to(z.device) for t in bb.patch_map(im))) for im, z, n0 in hints),
                  key=lambda h: h[2])

    def fn(pe: torch.Tensor) -> torch.Tensor:
        parts, at = [], 0
        for j, (im, z, n0, pt, ps) in enumerate(todo):
            mine = pe[n0:n0 + im.n_patches]
            if stats is None or j:
                hinted = reasoner.add_hint(z, mine, pt, ps)
            else:
                h = reasoner.hint(z, pt, ps)
                patch = mine.detach().float().norm(dim=-1).mean()
                stats["hint_ratio_t"] = h.norm(dim=-1).mean() / patch.clamp_min(1e-12)  # in the graph: a penalty
                stats["hint_norm"] = float(h.detach().norm(dim=-1).mean())
                stats["patch_norm"] = float(patch)
                hinted = (mine.float() + h).to(mine.dtype)
            parts += [pe[at:n0], hinted]
            at = n0 + im.n_patches
        return torch.cat(parts + [pe[at:]])

    return fn


def reencode(bb, reasoner, image, z: torch.Tensor, stats: dict | None = None) -> torch.Tensor:
    """H_v' = f_VE(x_v + r(z)): the image re-encoded with the hint at its patch embeddings."""
    with bb.hinted(hint_fn(bb, reasoner, [(image, z, 0)], stats=stats)):
        return bb.encode([image])


def prepare(bb, images, prompt: str, order: str, ablation: str | None, baseline: bool,
            pass2_layout: str = "user_turn", pass1_prompt: str | None = None):
    """(preprocessed image(s), plan) for one image or a list of k."""
    imgs = [bb.preprocess(im) for im in frames(images)]
    plan = build_plan(bb, prompt, imgs, order=order, ablation=ablation, baseline=baseline, pass2_layout=pass2_layout,
                      pass1_prompt=pass1_prompt)
    return (imgs if isinstance(images, (list, tuple)) else imgs[0]), plan


class GuideProcessor(LogitsProcessor):
    """A transformers logits processor applying an edgevr.constraint.Guide's mask (one row) to generate's scores:
    the oracle's constrained decoding. Each call first feeds the guide the token generate chose last."""

    def __init__(self, guide, prompt_len: int):
        self.guide, self.prompt_len = guide, prompt_len

    def __call__(self, input_ids: torch.LongTensor, scores: torch.FloatTensor) -> torch.FloatTensor:
        if input_ids.shape[1] > self.prompt_len:
            self.guide.advance(0, int(input_ids[0, -1]))
        allowed = torch.from_numpy(self.guide.allowed(scores.shape[-1])).to(scores.device)
        return scores.masked_fill(~allowed, float("-inf"))


def _generate(bb, ids: torch.Tensor, images, max_new_tokens: int, guide=None):
    extra = {} if guide is None else {"logits_processor": [GuideProcessor(guide, ids.shape[1])]}
    out = bb.model.generate(**bb.hf_inputs(ids, images), max_new_tokens=max_new_tokens, do_sample=False,
                            num_beams=1, temperature=None, top_p=None, top_k=None, output_logits=True,
                            return_dict_in_generate=True, **extra)
    return out.sequences[0, ids.shape[1]:].tolist(), [x[0].float() for x in out.logits]


def _text(bb, tokens: list[int], guide) -> str:
    return bb.decode(tokens) if guide is None else guide.text(0, tokens, bb.eos_ids)


def pass2_images(plan: Plan, images: list) -> list[tuple]:
    """(image i, kind) filling each of pass 2's image spans, in order."""
    k = len(images)
    return [(images[j % k], j % k, kind) for j, kind in enumerate(plan.pass2_images)]


@torch.no_grad()
def run_naive(bb, reasoner, images, plan: Plan, max_new_tokens: int = 16, guide=None) -> Result:
    """The oracle: pass 1 is a full forward of the transformers model; pass 2 re-runs everything (all 2k
    images through the encoder in one call, the whole sequence through the LLM) with transformers' own
    generate. images: one preprocessed image or the k of the plan. guide: an edgevr.constraint.Guide of one row
    (constrained decoding through a logits processor)."""
    images = frames(images)
    sw = Stopwatch()
    ids1 = torch.tensor([plan.pass1_ids])
    if plan.pass2_ids is None:
        with sw("generate"), bb.lora(False):  # the plain model
            tokens, logits = _generate(bb, ids1, images, max_new_tokens, guide)
        return Result(tokens, _text(bb, tokens, guide), "baseline", sw.ms, logits=logits)
    z = None
    if plan.needs_reasoner and reasoner is None:
        raise EdgevrError("this mode needs a reasoner: pass --reasoner DIR or random:SEED")
    if plan.self_hint:  # the control: each image's own encoding, no pass 1
        z = list(torch.split(bb.encode(images), [im.n_tokens for im in images]))
    elif plan.needs_reasoner:
        with sw("pass1"), bb.lora(True):
            out = bb.model(**bb.hf_inputs(ids1, images), output_hidden_states=True, return_dict=True)
            z = [image_states(bb, out.hidden_states[-1][0], ids1[0], i) for i in range(len(images))]
    ids2 = torch.tensor([plan.pass2_ids])
    spans = pass2_images(plan, images)
    hints, n_before = [], 0
    for im, i, kind in spans:
        if kind == REENCODED:
            hints.append((im, z[i], n_before))
        n_before += im.n_patches
    with sw("pass2"), bb.lora(False), bb.hinted(hint_fn(bb, reasoner, hints) if hints else None):
        tokens, logits = _generate(bb, ids2, [im for im, _, _ in spans], max_new_tokens, guide)
    return Result(tokens, _text(bb, tokens, guide), "naive", sw.ms, logits=logits)


def _pad_right(rows: list[list[int]], pad: int) -> tuple[torch.Tensor, torch.Tensor]:
    n = max(len(r) for r in rows)
    ids = torch.tensor([r + [pad] * (n - len(r)) for r in rows])
    mask = torch.tensor([[1] * len(r) + [0] * (n - len(r)) for r in rows])
    return ids, mask


def forward_full(bb, ids: torch.Tensor, mask: torch.Tensor, grids, image_embeds) -> torch.Tensor:
    """Whole (right-padded) sequences through the LLM, no cache: final hidden states (B, L, d)."""
    ids_np, mask_np = ids.numpy(), mask.numpy()
    pos = torch.from_numpy(bb.positions(ids_np, mask_np, grids))
    hidden, _ = bb.llm(bb.embed(ids, image_embeds), pos, bb.attention(ids_np, mask_np, ids.shape[1]))
    return hidden


def two_pass_loss(bb, reasoner, images, plans: list[Plan], answers: list[list[int]], reduction: str = "mean",
                  train_encoder: bool = False, final_lora: bool = False):
    """Training forward of the loop (Algorithm 1): pass 1 with LoRA on, re-encode each image with its hint
    through the frozen encoder, pass 2 with LoRA off over prompt + images + answer; cross-entropy on answer
    tokens only. images[b]: sample b's preprocessed image, or its k. Returns (loss, stats): stats has n_tokens
    (answer tokens) and the first image's mean hint and patch-embedding norms. reduction="sum" gives the summed
    token loss (for exact gradient accumulation). train_encoder=True lets gradient reach the vision encoder through
    the first encoding (training a backbone on the plain model's plans, edgevr.train.data.baseline_plan).
    final_lora=True keeps LoRA on in the last forward: on baseline plans, the plain+adapter control's loss (the
    plain model's one pass with its adapter)."""
    pad = bb.tokenizer.pad_token_id or 0
    rows = [frames(x) for x in images]
    flat = [im for row in rows for im in row]
    with torch.set_grad_enabled(train_encoder and torch.is_grad_enabled()):
        h_v = bb.encode(flat)
    split = list(torch.split(h_v, [im.n_tokens for im in flat]))
    per_image = [[split.pop(0) for _ in row] for row in rows]
    stats = {}
    second = [list(p) for p in per_image]
    if plans[0].needs_reasoner:
        ids1, m1 = _pad_right([p.pass1_ids for p in plans], pad)
        hidden1 = None
        if not plans[0].self_hint:  # the self_hint control's z is the encoding: no pass 1
            with bb.lora(True):
                hidden1 = forward_full(bb, ids1, m1, flat, h_v)
        with bb.lora(False):
            for b, row in enumerate(rows):
                for i, im in enumerate(row):
                    if plans[b].pass2_images[-1] == REENCODED:
                        z = per_image[b][i] if plans[b].self_hint else image_states(bb, hidden1[b], ids1[b], i)
                        second[b][i] = reencode(bb, reasoner, im, z, stats=stats if b == i == 0 else None)
    seqs = [p.pass2_ids + a for p, a in zip(plans, answers)]
    ids2, m2 = _pad_right(seqs, pad)
    labels = torch.full_like(ids2, -100)
    for b, (p, a) in enumerate(zip(plans, answers)):
        labels[b, len(p.pass2_ids):len(p.pass2_ids) + len(a)] = torch.tensor(a)
    parts = {ORIGINAL: per_image, REENCODED: second}
    spans = [(b, im, i, kind) for b, p in enumerate(plans) for im, i, kind in pass2_images(p, rows[b])]
    embeds = torch.cat([parts[kind][b][i] for b, _, i, kind in spans])
    with bb.lora(final_lora):
        hidden2 = forward_full(bb, ids2, m2, [im for _, im, _, _ in spans], embeds)
    logits = bb.logits(hidden2[:, :-1]).float()
    loss = torch.nn.functional.cross_entropy(logits.reshape(-1, logits.shape[-1]), labels[:, 1:].reshape(-1),
                                             ignore_index=-100, reduction=reduction)
    stats["n_tokens"] = int((labels[:, 1:] != -100).sum())
    return loss, stats
