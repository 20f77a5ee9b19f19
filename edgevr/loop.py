"""The two-pass loop's torch steps, shared by the torch backend, the trainer and the exporter's gate, and the
reference (naive) loop itself: two full passes through the transformers model."""

from __future__ import annotations

import numpy as np
import torch

from edgevr import index
from edgevr.errors import EdgevrError
from edgevr.result import Result, Stopwatch  # noqa: F401  (Result is re-exported)
from edgevr.sequence import MODES, ORIGINAL, REENCODED, Plan, build_plan  # noqa: F401


def image_states(bb, hidden: torch.Tensor, ids, image_index: int = 0) -> torch.Tensor:
    """Final-layer states at the tokens of the image_index-th image span of one sequence: (n_tokens, d)."""
    rows = index.span_rows(np.asarray(torch.as_tensor(ids).cpu()), bb.image_token_id, image_index)
    return hidden[torch.from_numpy(rows).to(hidden.device)]


def hint_fn(bb, reasoner, z: torch.Tensor, image, n_before: int = 0, stats: dict | None = None):
    """The patch-embedding transform that adds r(z) to one image's patches; patches of images before it
    in the same encoder call (n_before of them) pass through. `stats` gets the mean hint/patch norms."""
    pt, ps = (t.to(z.device) for t in bb.patch_map(image))

    def fn(pe: torch.Tensor) -> torch.Tensor:
        mine = pe[n_before:n_before + image.n_patches]
        if stats is None:
            hinted = reasoner.add_hint(z, mine, pt, ps)
        else:
            h = reasoner.hint(z, pt, ps)
            stats["hint_norm"] = float(h.detach().norm(dim=-1).mean())
            stats["patch_norm"] = float(mine.detach().float().norm(dim=-1).mean())
            hinted = (mine.float() + h).to(mine.dtype)
        return torch.cat([pe[:n_before], hinted, pe[n_before + image.n_patches:]])

    return fn


def reencode(bb, reasoner, image, z: torch.Tensor, stats: dict | None = None) -> torch.Tensor:
    """H_v' = f_VE(x_v + r(z)): the image re-encoded with the hint at its patch embeddings."""
    with bb.hinted(hint_fn(bb, reasoner, z, image, stats=stats)):
        return bb.encode([image])


def prepare(bb, image, prompt: str, order: str, ablation: str | None, baseline: bool):
    img = bb.preprocess(image)
    return img, build_plan(bb, prompt, img, order=order, ablation=ablation, baseline=baseline)


def _generate(bb, ids: torch.Tensor, images, max_new_tokens: int):
    out = bb.model.generate(**bb.hf_inputs(ids, images), max_new_tokens=max_new_tokens, do_sample=False,
                            num_beams=1, temperature=None, top_p=None, top_k=None, output_logits=True,
                            return_dict_in_generate=True)
    return out.sequences[0, ids.shape[1]:].tolist(), [x[0].float() for x in out.logits]


@torch.no_grad()
def run_naive(bb, reasoner, image, plan: Plan, max_new_tokens: int = 16) -> Result:
    """The oracle: pass 1 is a full forward of the transformers model; pass 2 re-runs everything (both
    images through the encoder, the whole sequence through the LLM) with transformers' own generate."""
    sw = Stopwatch()
    ids1 = torch.tensor([plan.pass1_ids])
    if plan.pass2_ids is None:
        with sw("generate"), bb.lora(False):  # the plain model
            tokens, logits = _generate(bb, ids1, [image], max_new_tokens)
        return Result(tokens, bb.decode(tokens), "baseline", sw.ms, logits=logits)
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
            tokens, logits = _generate(bb, ids2, images, max_new_tokens)
        else:
            with bb.hinted(hint_fn(bb, reasoner, z, image, n_before)):
                tokens, logits = _generate(bb, ids2, images, max_new_tokens)
    return Result(tokens, bb.decode(tokens), "naive", sw.ms, logits=logits)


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


def two_pass_loss(bb, reasoner, images, plans: list[Plan], answers: list[list[int]], reduction: str = "mean"):
    """Training forward of the loop (Algorithm 1): pass 1 with LoRA on, re-encode with the hint through the
    frozen encoder, pass 2 with LoRA off over prompt + images + answer; cross-entropy on answer tokens only.
    Returns (loss, stats): stats has n_tokens (answer tokens) and the first sample's mean hint and
    patch-embedding norms. reduction="sum" gives the summed token loss (for exact gradient accumulation)."""
    pad = bb.tokenizer.pad_token_id or 0
    with torch.no_grad():
        h_v = bb.encode(images)
    per_image = torch.split(h_v, [im.n_tokens for im in images])
    stats = {}
    second = list(per_image)
    if plans[0].needs_reasoner:
        ids1, m1 = _pad_right([p.pass1_ids for p in plans], pad)
        with bb.lora(True):
            hidden1 = forward_full(bb, ids1, m1, images, h_v)
        z = [image_states(bb, hidden1[b], ids1[b]) for b in range(len(plans))]
        with bb.lora(False):
            for b, im in enumerate(images):
                if plans[b].pass2_images[-1] == REENCODED:
                    second[b] = reencode(bb, reasoner, im, z[b], stats=stats if b == 0 else None)
    rows = [p.pass2_ids + a for p, a in zip(plans, answers)]
    ids2, m2 = _pad_right(rows, pad)
    labels = torch.full_like(ids2, -100)
    for b, (p, a) in enumerate(zip(plans, answers)):
        labels[b, len(p.pass2_ids):len(p.pass2_ids) + len(a)] = torch.tensor(a)
    parts = {ORIGINAL: per_image, REENCODED: second}
    embeds = torch.cat([parts[k][b] for b, p in enumerate(plans) for k in p.pass2_images])
    grids = [im for b, im in enumerate(images) for _ in plans[b].pass2_images]
    with bb.lora(False):
        hidden2 = forward_full(bb, ids2, m2, grids, embeds)
    logits = bb.logits(hidden2[:, :-1]).float()
    loss = torch.nn.functional.cross_entropy(logits.reshape(-1, logits.shape[-1]), labels[:, 1:].reshape(-1),
                                             ignore_index=-100, reduction=reduction)
    stats["n_tokens"] = int((labels[:, 1:] != -100).sum())
    return loss, stats
