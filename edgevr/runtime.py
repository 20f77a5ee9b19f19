"""The fast loop: the original image is encoded once, pass 2 runs only its new tokens on top of pass 1's
KV cache, then greedy decoding. Modes: baseline (pass 1 + decode), loop, adaptive, and naive (the
reference loop in edgevr.loop). Batches of B samples are left-padded per segment."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from transformers import DynamicCache

from edgevr.errors import EdgevrError
from edgevr.loop import MODES, Result, Stopwatch, decode, image_states, prepare, reencode, run_naive
from edgevr.sequence import REENCODED


@dataclass
class Batch:
    """Pass-2 layout of B samples: [pad][pass 1][pad][suffix]; pass 1 is the first L1 columns."""

    ids: torch.Tensor  # (B, L2)
    mask: torch.Tensor  # (B, L2) 1 = real token
    positions: torch.Tensor  # (B, L2) or (3, B, L2), for the whole pass-2 sequence
    L1: int


def _pad_left(rows: list[list[int]], pad: int) -> tuple[torch.Tensor, torch.Tensor]:
    n = max(len(r) for r in rows)
    ids = torch.tensor([[pad] * (n - len(r)) + r for r in rows])
    mask = torch.tensor([[0] * (n - len(r)) + [1] * len(r) for r in rows])
    return ids, mask


class Engine:
    def __init__(self, bb, reasoner=None, order: str = "image_first", ablation: str | None = None,
                 keep_logits: bool = False):
        self.bb, self.reasoner, self.order, self.ablation = bb, reasoner, order, ablation
        self.keep_logits = keep_logits
        self.pad_id = bb.tokenizer.pad_token_id if bb.tokenizer.pad_token_id is not None else 0

    @classmethod
    def load(cls, model: str, reasoner: str | None = "random:0", dtype: str = "fp32", order="image_first",
             ablation=None, quant: str = "none", seed: int = 0, device: str = "cpu") -> "Engine":
        from edgevr.backbones import load_backbone
        from edgevr.reasoner import resolve_reasoner

        bb = load_backbone(model, dtype=dtype, seed=seed, quant=quant, device=device)
        spec = None if ablation == "duplicate_image" else reasoner
        r = resolve_reasoner(spec, bb, no_mlp=ablation == "no_mlp")
        return cls(bb, r.to(bb.device) if r is not None else None, order, ablation)

    # --- public -------------------------------------------------------------------------------------------
    def answer(self, image, prompt: str, mode: str = "loop", tau: float = 0.9, max_new_tokens: int = 32) -> Result:
        return self.answer_batch([image], [prompt], mode, tau, max_new_tokens)[0]

    @torch.no_grad()
    def answer_batch(self, images, prompts, mode="loop", tau=0.9, max_new_tokens=32) -> list[Result]:
        if mode not in MODES:
            raise EdgevrError(f"unknown mode {mode!r}; use one of {', '.join(MODES)}")
        abl = None if self.ablation == "no_mlp" else self.ablation
        sw = Stopwatch()
        with sw("preprocess"):
            prepped = [prepare(self.bb, im, p, self.order, abl, baseline=mode == "baseline")
                       for im, p in zip(images, prompts)]
        imgs, plans = [x[0] for x in prepped], [x[1] for x in prepped]
        if mode == "naive":
            return [run_naive(self.bb, self.reasoner, im, pl, max_new_tokens) for im, pl in prepped]
        if mode == "adaptive" and len(prepped) > 1:  # each sample takes its own branch
            return [self._fast([im], [pl], mode, tau, max_new_tokens, Stopwatch())[0] for im, pl in prepped]
        if mode != "baseline" and any(p.needs_reasoner for p in plans) and self.reasoner is None:
            raise EdgevrError("this mode needs a reasoner: pass --reasoner DIR or random:SEED")
        return self._fast(imgs, plans, mode, tau, max_new_tokens, sw)

    # --- the fast loop -----------------------------------------------------------------------------------------
    def layout(self, imgs, plans) -> Batch:
        """Pass-2 ids/mask/positions for the batch (pass 1 only for the baseline)."""
        ids1, m1 = _pad_left([p.pass1_ids for p in plans], self.pad_id)
        if plans[0].pass2_ids is None or not plans[0].prefix_reuse:
            ids, mask = ids1, m1
            grids = imgs
        else:
            ids_s, m_s = _pad_left([p.suffix_ids for p in plans], self.pad_id)
            ids, mask = torch.cat([ids1, ids_s], 1), torch.cat([m1, m_s], 1)
            grids = [im for im in imgs for _ in range(2)]
        pos = self.bb.positions(ids, grids, attention_mask=mask)
        return Batch(ids, mask, pos, ids1.shape[1])

    def _prefill(self, ids, mask, pos, image_embeds, cache, start: int):
        """Run columns start: of the layout through the LLM on top of cache; returns final hidden states."""
        bb = self.bb
        chunk = ids[:, start:]
        x = bb.embed(chunk, image_embeds)
        p = pos[..., start:]
        if bb.kind == "gemma3":  # bidirectional image blocks: always our full-sequence masks
            m = bb.masks(ids, mask, cache, q_len=chunk.shape[1])
        else:  # no padding: let sdpa take its causal fast path instead of an explicit mask
            m = None if bool(mask.all()) else mask
        hidden, cache = bb.llm(x, p, m, cache=cache, use_cache=cache is not None)
        return hidden, cache

    def _fast(self, imgs, plans, mode, tau, max_new_tokens, sw) -> list[Result]:
        bb, B = self.bb, len(plans)
        if len({tuple(p.pass2_images) for p in plans}) > 1:
            raise EdgevrError("all samples of a batch must use the same sequence layout")
        with sw("layout"):
            lay = self.layout(imgs, plans)
        with sw("vision"):
            h_v = bb.encode(imgs)  # (sum tokens, d): the original images, encoded once
        per_image = torch.split(h_v, [im.n_tokens for im in imgs])
        lora = bb.peft_model is not None
        need_z = mode != "baseline" and plans[0].needs_reasoner
        prefix = (lay.ids[:, :lay.L1], lay.mask[:, :lay.L1], lay.positions[..., :lay.L1], h_v)
        hidden1 = None
        if need_z or not lora:  # with LoRA this pass only yields z: its adapter K/V are not kept
            with sw("pass1"), bb.lora(True):
                hidden1, cache = self._prefill(*prefix, None if lora else DynamicCache(), 0)
        if lora:  # pass 1's cache holds adapter K/V: the plain prefix (and pass 2) need an adapter-free one
            with sw("pass1_no_lora"), bb.lora(False):
                hidden_plain, cache = self._prefill(*prefix, DynamicCache(), 0)
        else:
            hidden_plain = hidden1
        logits = bb.logits(hidden_plain[:, -1]).float()
        probs = logits.softmax(-1).max(-1).values
        run_pass2 = mode in ("loop", "adaptive") and plans[0].pass2_ids is not None
        skip = torch.zeros(B, dtype=torch.bool)
        if mode == "adaptive":
            skip = probs > tau
            run_pass2 = run_pass2 and not bool(skip.all())
        results_cache, lay_final = cache, lay
        if run_pass2:
            z = [image_states(bb, hidden1[b], lay.ids[b, :lay.L1]) for b in range(B)] if need_z else None
            with sw("reasoner+reencode"):
                second = [reencode(bb, self.reasoner, imgs[b], z[b]) if plans[b].pass2_images[-1] == REENCODED
                          else per_image[b] for b in range(B)]
            second = torch.cat(second)
            with sw("pass2"), bb.lora(False):
                if plans[0].prefix_reuse:
                    hidden2, cache2 = self._prefill(lay.ids, lay.mask, lay.positions, second, cache, lay.L1)
                else:  # no_original: the re-encoded image replaces the original, nothing to reuse
                    cache2 = DynamicCache()
                    hidden2, cache2 = self._prefill(lay.ids, lay.mask, lay.positions, second, cache2, 0)
            logits, results_cache = bb.logits(hidden2[:, -1]).float(), cache2
        else:
            lay_final = Batch(lay.ids[:, :lay.L1], lay.mask[:, :lay.L1], lay.positions[..., :lay.L1], lay.L1)
        with sw("decode"), bb.lora(False):
            tokens, step_logits = self._greedy(logits, results_cache, lay_final, max_new_tokens)
        return [Result(tokens[b], decode(bb, tokens[b]), mode, dict(sw.ms), skipped_pass2=not run_pass2,
                       first_token_prob=float(probs[b]),
                       logits=[x[b] for x in step_logits[:len(tokens[b])]] if self.keep_logits else None)
                for b in range(B)]

    def _greedy(self, logits, cache, lay: Batch, max_new_tokens: int) -> list[list[int]]:
        bb, B = self.bb, logits.shape[0]
        last = lay.positions[..., -1:]  # (B, 1) or (3, B, 1)
        if last.dim() == 3:
            last = last.amax(0, keepdim=True).expand(3, -1, -1)
        mask = lay.mask
        out = [[] for _ in range(B)]
        alive = torch.ones(B, dtype=torch.bool)
        kept = []
        for step in range(max_new_tokens):
            if self.keep_logits:
                kept.append(logits)
            nxt = logits.argmax(-1)
            for b in range(B):
                if alive[b]:
                    out[b].append(int(nxt[b]))
                    if int(nxt[b]) in bb.eos_ids:
                        alive[b] = False
            if not alive.any() or step == max_new_tokens - 1:
                break
            mask = torch.cat([mask, torch.ones(B, 1, dtype=mask.dtype)], 1)
            x = bb.embed(nxt[:, None], None)
            pos = last + 1 + step
            m = mask if (B > 1 or not bool(mask.all())) else None
            if bb.kind == "gemma3" and m is not None:
                ids = torch.cat([lay.ids, torch.full((B, step + 1), -1)], 1)
                m = bb.masks(ids, mask, cache, q_len=1)
            hidden, cache = bb.llm(x, pos, m, cache=cache, use_cache=True)
            logits = bb.logits(hidden[:, -1]).float()
        return out, kept
