"""The loop driver on its own, without torch: a small numpy backend (a one-layer attention over positions, exact in
float64) runs edgevr.driver.Driver, and every answer must equal a reference written from the sequence contract
alone — pass 1 in full, z at its image spans, the re-encodings, then pass 2's own tokens from scratch — whatever
the driver reuses, masks, crops or caches: both orders, both pass-2 layouts, ablations, batches whose rows share
different prefixes, adaptive, the frame cache."""

import contextlib

import numpy as np
import pytest
from conftest import random_image

from edgevr import index
from edgevr.driver import Call, Driver, Seq
from edgevr.framecache import FrameCache
from edgevr.sequence import ORDERS, PASS2_LAYOUTS, build_plan

D, VOCAB, IMAGE = 8, 256, 1
RNG = np.random.default_rng(0)
EMBED, OUT = RNG.standard_normal((VOCAB, D)), RNG.standard_normal((D, VOCAB))


class Text:
    placeholder, max_positions = "<image>", None

    def chat_prompt(self, content):
        return "user:" + "".join(self.placeholder if c["type"] == "image" else c["text"] for c in content) + "\nbot:"

    def image_span(self, n):
        return "[" + "\x01" * n + "]"

    def encode_text(self, s):
        return list(s.encode())

    encode_user_text = encode_text

    def decode(self, ids):
        return bytes(i % 128 for i in ids).decode("ascii", "replace")


class NumpyBackend:
    """The driver's Backend protocol. hidden[q] = mean of the visible keys' embeddings weighted by cos(0.3 * (pos_q -
    pos_k)): a wrong position, a key that should be masked or a missing one changes every later logit."""

    text, eos_ids, pad_id, image_token_id, has_lora = Text(), {0}, 2, IMAGE, False

    def sync(self):
        pass

    def preprocess(self, image):
        px = np.asarray(image, dtype=np.float64)
        return type("Px", (), dict(n_tokens=2 + image.size[0] % 3, n_patches=0, px=px))()

    def positions(self, ids, mask, images):
        return index.linear_positions(mask)

    def encode(self, images):
        return [np.resize(im.px.mean((0, 1)) / 255, (im.n_tokens, D)) * np.linspace(0.5, 1.5, D) for im in images]

    def reencode(self, image, z):
        return self.encode([image])[0] + 0.1 * z.mean(0)

    def has_reasoner(self):
        return True

    def cat(self, embeds):
        return np.concatenate(embeds)

    def new_cache(self):
        return dict(k=np.zeros((0, 0, D)), p=np.zeros((0, 0), dtype=np.int64))

    def fork(self, cache):
        return {k: v.copy() for k, v in cache.items()}

    def crop(self, cache, n):
        return dict(k=cache["k"][:, :n], p=cache["p"][:, :n])

    def lora(self, on):
        return contextlib.nullcontext()

    def prefill(self, seq, start, stop, image_embeds, cache):
        x = EMBED[seq.ids[:, start:stop]]
        if image_embeds is not None:
            at = np.argwhere(seq.ids[:, start:stop] == IMAGE)
            x[at[:, 0], at[:, 1]] = image_embeds[:len(at)]
        cache = self.new_cache() if cache is None or not cache["k"].size else cache
        k = np.concatenate([cache["k"], x], 1) if cache["k"].size else x
        p = np.concatenate([cache["p"], seq.positions[:, start:stop]], 1) if cache["p"].size else \
            seq.positions[:, start:stop]
        assert k.shape[1] == stop, "the cache must hold exactly the columns before this chunk"
        mask = seq.mask[:, :stop].astype(bool)
        hidden = np.zeros_like(x)
        for j, q in enumerate(range(start, stop)):
            see = mask.copy()
            see[:, q + 1:] = False
            see[:, q] = True
            w = np.cos(0.3 * (p[:, q:q + 1] - p)) * see
            hidden[:, j] = (w[..., None] * k).sum(1) / see.sum(1, keepdims=True)
        return hidden, hidden[:, -1] @ OUT, dict(k=k, p=p)

    def rows(self, hidden, b, rows):
        return hidden[b, rows]

    def host(self, logits):
        e = np.exp(logits - logits.max(-1, keepdims=True))
        return logits.argmax(-1).tolist(), (e.max(-1) / e.sum(-1)).tolist()

    def step(self, seq, tokens, cache):
        _, logits, cache = self.prefill(seq, seq.ids.shape[1] - 1, seq.ids.shape[1], None, cache)
        return logits, cache

    def nbytes(self, x):
        return getattr(x, "nbytes", 0) + getattr(getattr(x, "px", None), "nbytes", 0)


def reference(be, image, prompt, order, layout, ablation, n_new, mode="loop"):
    """The contract read literally: whole passes from scratch, no reuse of any kind."""
    px = [be.preprocess(image)]
    plan = build_plan(be.text, prompt, px, order=order, ablation=ablation, baseline=mode == "baseline",
                      pass2_layout=layout)

    def whole(ids, embeds):
        ids = np.array([ids])
        seq = Seq(ids, np.ones_like(ids), be.positions(ids, np.ones_like(ids), None), ids.shape[1])
        hidden, logits, cache = be.prefill(seq, 0, ids.shape[1], embeds, be.new_cache())
        return seq, hidden, logits, cache

    seq, hidden, logits, cache = whole(plan.pass1_ids, be.cat(be.encode(px)))
    if mode != "baseline":
        z = hidden[0, index.span_rows(np.array(plan.pass1_ids), IMAGE, 0)]
        fill = {"original": be.encode(px)[0], "reencoded": be.reencode(px[0], z)}
        seq, _, logits, cache = whole(plan.pass2_ids, be.cat([fill[k] for k in plan.pass2_images]))
    out = []
    for step in range(n_new):
        top = int(logits[0].argmax())
        out.append(top)
        if step == n_new - 1:
            break
        pos = index.next_positions(seq.positions, 0)
        seq = Seq(np.concatenate([seq.ids, [[top]]], 1), np.concatenate([seq.mask, [[1]]], 1),
                  np.concatenate([seq.positions, pos], -1), seq.L1)
        logits, cache = be.step(seq, [top], cache)
    return out


PROMPTS = ["who waits?", "is the door on the left open, and who stands near it?", "go"]


@pytest.mark.parametrize("order", ORDERS)
@pytest.mark.parametrize("layout", PASS2_LAYOUTS)
@pytest.mark.parametrize("ablation", [None, "duplicate_image", "no_original"])
def test_the_driver_answers_as_the_contract_reads(order, layout, ablation):
    be = NumpyBackend()
    drv = Driver(be, order, ablation, pass2_layout=layout)
    imgs = [random_image(s, (40 + 7 * s, 30)) for s in range(3)]
    got = drv.answer_batch(imgs, PROMPTS, Call("loop", max_new_tokens=6))  # rows with different prefixes
    for img, prompt, res in zip(imgs, PROMPTS, got):
        assert res.tokens == reference(be, img, prompt, order, layout, ablation, 6)
        assert res.tokens == drv.answer_batch([img], [prompt], Call("loop", max_new_tokens=6))[0].tokens


@pytest.mark.parametrize("layout", PASS2_LAYOUTS)
def test_adaptive_and_the_frame_cache_change_no_answer(layout):
    be = NumpyBackend()
    img, prompt = random_image(4, (47, 30)), PROMPTS[1]
    loop, base = (reference(be, img, prompt, "image_first", layout, None, 5, m) for m in ("loop", "baseline"))
    drv = Driver(be, pass2_layout=layout)
    assert drv.answer_batch([img], [prompt], Call("adaptive", tau=1.0, max_new_tokens=5))[0].tokens == loop
    assert drv.answer_batch([img], [prompt], Call("adaptive", tau=0.0, max_new_tokens=5))[0].tokens == base
    cached = Driver(be, pass2_layout=layout, frame_cache=FrameCache(1 << 24))
    first, second = (cached.answer_batch([img], [prompt], Call("loop", max_new_tokens=5))[0] for _ in range(2))
    assert first.tokens == second.tokens == loop and not first.cache_hit and second.cache_hit
