"""The two-pass loop, written once, over a small backend protocol (torch-free).

preprocess -> encode the originals once -> pass-1 prefill -> adaptive decision -> z at the image tokens ->
reasoner + hint -> re-encode -> pass-2 suffix prefill on pass 1's cache (its shared prefix; or the whole pass 2
for `no_original`) -> greedy decode. `edgevr.runtime.TorchBackend` and `edgevr.deploy.engine.OnnxBackend` implement
the protocol; the naive reference (edgevr.loop.run_naive) stays an independent oracle on transformers' own
forward/generate. Batches of B samples are left-padded per segment: [pad][pass 1][pad][suffix], pass 2 masking pass 1's
columns past its shared prefix.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, replace
from typing import Any, Callable, Protocol

import numpy as np

from edgevr import index
from edgevr.constraint import Guide, tokenizer
from edgevr.errors import EdgevrError
from edgevr.framecache import FrameCache, FrameEntry, PrefixEntry, Scope, image_digest
from edgevr.result import Result, Stopwatch
from edgevr.sequence import (MODES, ORIGINAL, REENCODED, Plan, build_plan, check_context, check_layout,  # noqa: F401
                             frames)

FAST_MODES = ("baseline", "loop", "adaptive")


@dataclass
class Seq:
    """The token layout of a batch; the first L1 columns come from pass 1 (all of them in pass 1; pass 2's shared
    prefix in pass 2). Grows by one column per decode step."""

    ids: np.ndarray  # (B, L) int64
    mask: np.ndarray  # (B, L) 1 = a token of this pass
    positions: np.ndarray  # (B, L) or (3, B, L)
    L1: int


class Backend(Protocol):
    """What the driver needs from a runtime. Arrays it hands back (embeddings, hidden states, logits, caches)
    are the backend's own (torch tensors, numpy arrays, OrtValues); the driver only passes them on."""

    text: Any  # the text side edgevr.sequence.build_plan reads, plus decode(tokens) -> str
    eos_ids: set
    pad_id: int
    image_token_id: int
    has_lora: bool

    def sync(self) -> None: ...  # make device work visible to the clock
    def preprocess(self, image) -> Any: ...  # -> an image with .n_tokens, .n_patches
    def positions(self, ids: np.ndarray, mask: np.ndarray, images: list) -> np.ndarray: ...
    def encode(self, images: list) -> list: ...  # per image: (n_tokens, d) embeddings
    def reencode(self, image, z) -> Any: ...  # the image encoded with r(z) added at its patch embeddings
    def has_reasoner(self) -> bool: ...
    def cat(self, embeds: list) -> Any: ...
    def new_cache(self) -> Any: ...
    def fork(self, cache) -> Any: ...  # an independent copy the next prefill may extend
    def crop(self, cache, n: int) -> Any: ...  # the cache of its first n columns
    def lora(self, on: bool) -> contextlib.AbstractContextManager: ...
    # columns [start, stop) of seq on top of cache (None: keep no cache) -> (hidden, last-column logits, cache)
    def prefill(self, seq: Seq, start: int, stop: int, image_embeds, cache) -> tuple: ...
    def rows(self, hidden, b: int, rows: np.ndarray) -> Any: ...  # hidden[b, rows]
    def host(self, logits) -> tuple[list[int], list[float]]: ...  # per row: argmax and max probability (logits[b]: row b)
    def mask(self, logits, allowed: np.ndarray) -> Any: ...  # the logits with -inf where allowed (B, V) is False
    def step(self, seq: Seq, tokens: list[int], cache) -> tuple: ...  # one new column -> (logits, cache)
    def nbytes(self, x) -> int: ...  # bytes held by one value it handed out (framecache.total_bytes walks lists)


class Held:
    """The frame-cache entries one request uses: each checked out once (pinned), committed once with the
    backend's byte count when the request succeeds, released when it fails."""

    def __init__(self, cache: FrameCache | None, size: Callable[[Any], int]):
        self.cache, self.size, self.entries = cache, size, {}

    def get(self, key, make=lambda: None) -> tuple[Any, bool]:
        """(entry, hit); make() builds the entry of a miss (None: the request fills it in with put)."""
        if key not in self.entries:
            self.entries[key] = self.cache.checkout(key, make)
        return self.entries[key]

    def put(self, key, entry) -> None:
        self.entries[key] = (entry, self.entries[key][1])

    def commit(self) -> None:
        for key, (entry, _) in self.entries.items():
            if entry is None:
                self.cache.release(key)
            else:
                self.cache.commit(key, entry, entry.nbytes(self.size))
        self.entries = {}

    def release(self) -> None:
        for key in self.entries:
            self.cache.release(key)
        self.entries = {}


@dataclass
class Call:
    """One answer_batch call's options."""

    mode: str = "loop"
    tau: float = 0.9
    max_new_tokens: int = 32
    keep_logits: bool = False
    force_tokens: list | None = None  # teacher forcing (export gate): feed these instead of the argmax
    on_token: Callable[[int, int], None] | None = None  # (sample, token) as each token is decoded
    should_stop: Callable[[], bool] | None = None  # checked after pass 1, after the re-encode, before each decode step
    constraints: list | None = None  # per row: an edgevr.constraint.Constraint or None (free); None: all free
    pass1_prompts: list | None = None  # per row: what pass 1 reads instead of the prompt (None: the prompt)


def check_pass1_prompts(call: Call, n: int) -> None:
    """A separate pass-1 prompt (the mismatched-question control) only where pass 2 always runs."""
    if call.pass1_prompts is None:
        return
    if len(call.pass1_prompts) != n:
        raise EdgevrError(f"{len(call.pass1_prompts)} pass-1 prompts for {n} samples")
    if call.mode not in ("loop", "naive"):
        raise EdgevrError(f"a separate pass-1 prompt needs mode loop (or naive), not {call.mode}: pass 1 must not "
                          f"answer")


def suffix_spans(plan: Plan, image_token: int) -> int:
    """Image spans of pass 2 past its shared prefix with pass 1 (the k new ones, or all 2k)."""
    blocks = index.image_blocks(plan.pass2_ids, image_token)  # a shared prefix never ends inside a span
    return int(blocks.max(initial=0) - blocks[:plan.reuse].max(initial=0))


def pad_left(rows: list[list[int]], pad: int) -> tuple[np.ndarray, np.ndarray]:
    n = max(len(r) for r in rows)
    ids = np.array([[pad] * (n - len(r)) + r for r in rows], dtype=np.int64)
    mask = np.array([[0] * (n - len(r)) + [1] * len(r) for r in rows], dtype=np.int64)
    return ids, mask


def layout(be: Backend, imgs: list[list], plans: list[Plan], pass2: bool) -> tuple[Seq, Seq | None]:
    """(pass 1, pass 2 or None). Pass 2 (prefix reuse) is pass 1's first P columns + the suffix pass2_ids[reuse:],
    P the widest row's shared prefix (a narrower row masks off its pass-1 columns past its own; with one row there
    are none), its L1 = P; pass 2 alone (no_original) is pass 1's columns. imgs[b] are sample b's k images, in the
    order of their spans; pass 2's spans are the k, then k more."""
    ids1, m1 = pad_left([p.pass1_ids for p in plans], be.pad_id)
    L1 = ids1.shape[1]
    seq1 = Seq(ids1, m1, be.positions(ids1, m1, [im for row in imgs for im in row]), L1)
    if not pass2:
        return seq1, None
    if not plans[0].prefix_reuse:
        return seq1, seq1
    ends = [L1 - len(p.pass1_ids) + p.reuse for p in plans]
    P = max(ends)
    shared = m1[:, :P].copy()
    for b, end in enumerate(ends):
        shared[b, end:] = 0
    ids_s, m_s = pad_left([p.suffix_ids for p in plans], be.pad_id)
    ids, mask = np.concatenate([ids1[:, :P], ids_s], 1), np.concatenate([shared, m_s], 1)
    pos = be.positions(ids, mask, [im for row in imgs for im in list(row) * 2])
    return seq1, Seq(ids, mask, np.concatenate([seq1.positions[..., :P], pos[..., P:]], -1), P)


def as_frames(images) -> list[list]:
    """Each sample's images as a list: one image, or a sequence of k."""
    return [frames(x) for x in images]


def _stop(call: Call) -> bool:
    return call.should_stop is not None and bool(call.should_stop())


def _stopped(B: int, call: Call, sw: Stopwatch, skipped_pass2: bool, hit: bool) -> list[Result]:
    """What a call stopped at a boundary before its first token answers: no tokens (the frame cache keeps the
    work that was done)."""
    return [Result([], "", call.mode, dict(sw.ms), skipped_pass2=skipped_pass2, spans=list(sw.spans), cache_hit=hit)
            for _ in range(B)]


class Driver:
    """The loop over one backend, with the engine's fixed settings (order, ablation) and an optional exact
    frame cache (edgevr.framecache.FrameCache)."""

    def __init__(self, backend: Backend, order: str = "image_first", ablation: str | None = None,
                 frame_cache: FrameCache | None = None, pass2_layout: str = "user_turn", scope: Scope = Scope()):
        """scope: whose work this driver's cache entries are (engines sharing one frame cache never share an
        entry unless their scopes and settings are equal)."""
        self.be, self.order, self.ablation, self.frame_cache = backend, order, ablation, frame_cache
        self.pass2_layout = check_layout(pass2_layout)
        self.scope = scope
        self._tok = None

    def guide(self, constraints: list) -> Guide:
        """One call's matchers over this backend's tokenizer (llguidance's, built once)."""
        if self._tok is None:
            self._tok = tokenizer(self.be.text.tokenizer_json, self.be.eos_ids)
        return Guide(constraints, self._tok)

    def plan(self, imgs, prompt: str, baseline: bool, pass1_prompt: str | None = None) -> Plan:
        abl = None if self.ablation == "no_mlp" else self.ablation  # no_mlp is a property of the reasoner
        return build_plan(self.be.text, prompt, imgs, order=self.order, ablation=abl, baseline=baseline,
                          pass2_layout=self.pass2_layout, pass1_prompt=pass1_prompt)

    def answer_batch(self, images, prompts, call: Call) -> list[Result]:
        """images[b]: sample b's image, or its k images (every sample of a batch has the same k)."""
        if call.mode not in FAST_MODES:
            raise EdgevrError(f"unknown mode {call.mode!r}; use one of {', '.join(FAST_MODES)}")
        if len(images) != len(prompts) or not images:
            raise EdgevrError(f"{len(images)} samples of images for {len(prompts)} prompts")
        frames = as_frames(images)
        if any(not f for f in frames):
            raise EdgevrError("a prompt needs at least one image")
        if call.constraints is not None and (len(call.constraints) != len(frames) or call.force_tokens is not None):
            raise EdgevrError("constraints: one per sample, and none with forced tokens")
        check_pass1_prompts(call, len(frames))
        if call.mode == "adaptive" and len(frames) > 1:  # each sample takes its own branch
            rows = call.constraints or [None] * len(frames)
            return [self.answer_batch([f], [p], replace(call, constraints=None if c is None else [c]))[0]
                    for f, p, c in zip(frames, prompts, rows)]
        held = Held(self.frame_cache, self.be.nbytes) if self.frame_cache is not None else None
        try:
            out = self._answer(frames, prompts, call, held)
        except BaseException:
            if held is not None:
                held.release()
            raise
        if held is not None:
            held.commit()
        return out

    def _answer(self, frames, prompts, call: Call, held: Held | None) -> list[Result]:
        sw = Stopwatch(self.be.sync)
        with sw("preprocess"):
            digests = [[image_digest(im) for im in f] for f in frames] if held is not None else None
            imgs = [[self._preprocess(im, held, digests and digests[b][i]) for i, im in enumerate(f)]
                    for b, f in enumerate(frames)]
            firsts = call.pass1_prompts or [None] * len(prompts)
            plans = [self.plan(im, p, baseline=call.mode == "baseline", pass1_prompt=q)
                     for im, p, q in zip(imgs, prompts, firsts)]
        if len({tuple(p.pass2_images) for p in plans}) > 1 or len({len(f) for f in frames}) > 1:
            raise EdgevrError("all samples of a batch must use the same sequence layout (and number of images)")
        n_new = call.max_new_tokens if call.force_tokens is None else len(call.force_tokens)
        for p in plans:
            check_context(p, n_new, self.be.text.max_positions, pass2=call.mode != "baseline")
        if call.mode != "baseline" and plans[0].needs_reasoner and not self.be.has_reasoner():
            raise EdgevrError("this mode needs a reasoner: pass --reasoner DIR or random:SEED")
        return self._run(imgs, plans, digests, held, call, sw)

    # --- stages ------------------------------------------------------------------------------------------------
    def _preprocess(self, image, held: Held | None, digest):
        if held is None:
            return self.be.preprocess(image)
        entry, _ = held.get(self._frame_key(digest), FrameEntry)
        if entry.pixels is None:
            entry.pixels = self.be.preprocess(image)
        return entry.pixels

    def _encode(self, imgs: list[list], digests, held: Held | None) -> tuple[list[list], bool]:
        """The originals, encoded once, in one encoder call (per frame, with the frame cache)."""
        flat = [im for row in imgs for im in row]
        entries = None if held is None else [held.get(self._frame_key(d))[0] for row in digests for d in row]
        got = [None] * len(flat) if entries is None else [e.vision for e in entries]
        todo = [j for j, g in enumerate(got) if g is None]
        if todo:
            for j, h in zip(todo, self.be.encode([flat[j] for j in todo])):
                got[j] = h
                if entries is not None:
                    entries[j].vision = h
        out, j = [], 0
        for row in imgs:
            out.append(got[j:j + len(row)])
            j += len(row)
        return out, entries is not None and not todo

    def _prefix_key(self, plans, digests, seq: Seq):
        """The question-independent prefix of pass 1: in image_first order, everything up to the end of the last
        image span (the LLM states there depend only on the tokens before them). None where nothing may be
        reused: batches, LoRA (pass 1's adapter K/V are not pass 2's), prompt_first."""
        if digests is None or len(plans) != 1 or self.be.has_lora or self.order != "image_first":
            return None, 0
        k = index.span_end(seq.ids[0, :seq.L1], self.be.image_token_id, len(digests[0]) - 1)
        settings = (self.scope, self.order, self.ablation, self.pass2_layout)
        return ("prefix", settings, tuple(digests[0]), tuple(int(t) for t in seq.ids[0, :k])), k

    def _frame_key(self, digest: str):
        """A frame's pixels and original encoding depend only on the weights that encoded it."""
        return ("frame", self.scope.vision, digest)

    def _run(self, imgs, plans, digests, held: Held | None, call: Call, sw: Stopwatch) -> list[Result]:
        be, B = self.be, len(plans)
        pass2_possible = call.mode != "baseline" and plans[0].pass2_ids is not None
        with sw("layout"):
            seq, seq2 = layout(be, imgs, plans, pass2_possible)
        with sw("vision"):
            h_v, hit = self._encode(imgs, digests, held)
        key, k = self._prefix_key(plans, digests, seq)
        entry = held.get(key)[0] if key is not None else None
        hit = hit or entry is not None
        need_z = pass2_possible and plans[0].needs_reasoner and not plans[0].self_hint
        # pass 2 continues pass 1's cache at its shared prefix: pass 1 stops there, and computes its own question /
        # answer cue after it only where its logits are needed (adaptive's decision)
        shared = seq2.L1 if pass2_possible and plans[0].prefix_reuse else seq.L1
        # a pass-1 prompt of its own (the mismatched question) may part from pass 2's before the images end: pass 1
        # then runs through them for z, and pass 2 continues from the shared prefix only
        stop = max(shared, self._images_end(seq, len(h_v[0]))) if need_z else shared
        logits, cache, z, entry = self._pass1(seq, h_v, need_z, key, k, entry, held, sw, stop)
        if stop > shared:
            cache, logits = be.crop(cache, shared), None
        if pass2_possible and plans[0].self_hint:  # the control: the hint from each image's own encoding
            z = [list(row) for row in h_v]
        run_pass2 = pass2_possible and call.mode in ("loop", "adaptive")
        guide = None if call.constraints is None else self.guide(call.constraints)
        if call.mode == "adaptive":
            if shared < seq.L1:
                with sw("pass1"), be.lora(False):
                    _, logits, cache = be.prefill(seq, shared, seq.L1, None, cache)
            _, probs = be.host(self._masked(logits, guide, sw))  # the first token's probability under the constraint
            if all(p > call.tau for p in probs):
                run_pass2 = False
            elif shared < seq.L1:
                cache = be.crop(cache, shared)
        if _stop(call):
            return _stopped(B, call, sw, not run_pass2, hit)
        with be.lora(False):  # pass 2 and decoding are the plain model's
            if run_pass2:
                with sw("reasoner+reencode"):
                    rows2 = [self._second(imgs[b], h_v[b], z[b] if z else None, plans[b], entry) for b in range(B)]
                    extra = suffix_spans(plans[0], be.image_token_id) - len(imgs[0]) if plans[0].prefix_reuse else 0
                    # originals past the shared prefix too (a pass-1 prompt of its own parts from pass 2 before them)
                    second = be.cat([e for b in range(B) for e in list(h_v[b][len(h_v[b]) - extra:] if extra else [])
                                     + list(rows2[b])])
                if _stop(call):
                    return _stopped(B, call, sw, False, hit)
                with sw("pass2"):
                    seq = seq2
                    if plans[0].prefix_reuse:
                        _, logits, cache = be.prefill(seq, seq.L1, seq.ids.shape[1], second, cache)
                    else:  # no_original: the re-encoded images replace the originals, nothing to reuse
                        _, logits, cache = be.prefill(seq, 0, seq.ids.shape[1], second, be.new_cache())
            _, probs = be.host(self._masked(logits, guide, sw))
            tokens, kept = self._greedy(logits, cache, seq, call, sw, guide)
        texts = [guide and guide.text(b, tokens[b], be.eos_ids) for b in range(B)]
        return [Result(tokens[b], be.text.decode(tokens[b]) if texts[b] is None else texts[b], call.mode,
                       dict(sw.ms), skipped_pass2=not run_pass2,
                       first_token_prob=probs[b], spans=list(sw.spans), cache_hit=hit,
                       logits=[x[b] for x in kept[:len(tokens[b])]] if call.keep_logits else None)
                for b in range(B)]

    def _pass1(self, seq: Seq, h_v: list[list], need_z: bool, key, k: int, entry, held, sw: Stopwatch, stop: int):
        """Pass-1 prefill of columns [0, stop) -> (last logits or None, the plain model's cache, z[b][i] per sample
        and image or None, frame-cache entry)."""
        be, B = self.be, seq.ids.shape[0]
        h_all = be.cat([h for row in h_v for h in row])
        n_img = len(h_v[0])
        z = logits = None
        if be.has_lora:
            if need_z:  # pass 1 with the adapters only yields z: its K/V are not pass 2's
                with sw("pass1"), be.lora(True):
                    hidden1, _, _ = be.prefill(seq, 0, stop, h_all, None)
                z = [self._z(hidden1, seq, b, 0, n_img) for b in range(B)]
            with sw("pass1_no_lora"), be.lora(False):
                _, logits, cache = be.prefill(seq, 0, stop, h_all, be.new_cache())
        elif key is None:
            with sw("pass1"):
                hidden1, logits, cache = be.prefill(seq, 0, stop, h_all, be.new_cache())
            z = [self._z(hidden1, seq, b, 0, n_img) for b in range(B)] if need_z else None
        else:  # two chunks, split where the frame cache takes over: a hit and a miss compute the same thing
            with sw("pass1"):
                if entry is None:
                    hidden_k, _, cache = be.prefill(seq, 0, k, h_all, be.new_cache())
                    entry = PrefixEntry(self._z(hidden_k, seq, 0, 0, n_img), be.fork(cache))
                    held.put(key, entry)
                else:
                    cache = be.fork(entry.cache)
                if stop > k:
                    _, logits, cache = be.prefill(seq, k, stop, None, cache)
            z = [entry.z]
        return logits, cache, z, entry

    def _images_end(self, seq: Seq, n_img: int) -> int:
        """The column after the last of pass 1's image spans, over the rows."""
        return max(index.span_end(seq.ids[b, :seq.L1], self.be.image_token_id, n_img - 1)
                   for b in range(seq.ids.shape[0]))

    def _z(self, hidden, seq: Seq, b: int, start: int, n_img: int) -> list:
        """Final-layer states at each of row b's first n_img image spans; hidden holds columns start: of seq."""
        ids = seq.ids[b, :seq.L1]
        return [self.be.rows(hidden, b, index.span_rows(ids, self.be.image_token_id, i) - start)
                for i in range(n_img)]

    def _second(self, imgs, h_v, z, plan: Plan, entry) -> list:
        """What fills pass 2's k new image spans (no_original: its only k): the originals again, or each image
        re-encoded with the hint from its own z_i."""
        kinds = plan.pass2_images[-len(imgs):]
        if kinds[0] == ORIGINAL:
            return list(h_v)
        assert all(x == REENCODED for x in kinds)
        if entry is not None:
            if entry.reencoded is None:
                entry.reencoded = [self.be.reencode(im, zi) for im, zi in zip(imgs, z)]
            return entry.reencoded
        return [self.be.reencode(im, zi) for im, zi in zip(imgs, z)]

    def _masked(self, logits, guide: Guide | None, sw: Stopwatch):
        if guide is None:
            return logits
        with sw("constraint"):
            return self.be.mask(logits, guide.allowed(logits.shape[-1]))

    def _greedy(self, logits, cache, seq: Seq, call: Call, sw: Stopwatch, guide: Guide | None = None):
        be, B = self.be, seq.ids.shape[0]
        forced = call.force_tokens
        n = call.max_new_tokens if forced is None else len(forced)
        out, kept = [[] for _ in range(B)], []
        alive = [True] * B
        for step in range(n):
            if call.keep_logits:
                kept.append(logits)
            top, _ = be.host(self._masked(logits, guide, sw))
            for b in range(B):
                if alive[b]:
                    out[b].append(top[b])
                    if guide is not None:
                        with sw("constraint"):
                            guide.advance(b, top[b])
                    if call.on_token is not None:
                        call.on_token(b, top[b])
                    if forced is None and top[b] in be.eos_ids:
                        alive[b] = False
            if not any(alive) or step == n - 1 or _stop(call):
                break
            feed = [forced[step]] * B if forced is not None else top
            with sw("decode"):
                pos = index.next_positions(seq.positions, 0)
                seq = Seq(np.concatenate([seq.ids, np.array(feed, dtype=np.int64)[:, None]], 1),
                          np.concatenate([seq.mask, np.ones((B, 1), dtype=np.int64)], 1),
                          np.concatenate([seq.positions, pos], -1), seq.L1)
                logits, cache = be.step(seq, feed, cache)
        return out, kept
