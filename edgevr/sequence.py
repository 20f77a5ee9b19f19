"""The one definition of the two-pass token sequence, for k >= 1 images per prompt.

pass 1 = the plain model's prompt: the chat template over [image_1 .. image_k, question] (image_first) or
         [question, image_1 .. image_k] (prompt_first), ending with the generation prompt.
pass 2, by the pass-2 layout:
  user_turn (the paper's, the default): the chat template over [image_1 .. image_k, image'_1 .. image'_k,
         question] (image_first) or [question, image_1 .. image_k, image'_1 .. image'_k] (prompt_first): both
         images in the user turn, then the generation prompt. All originals come before all re-encodings, so pass
         2 shares pass 1's tokens (and positions) up to the end of the last original span (in prompt_first,
         the question too): that much of pass 1's KV cache serves pass 2 exactly, and only the re-encoded spans
         and the text after them are new. Interleaving (image_1, image'_1, image_2, ...) would end the shared
         prefix at the first re-encoding.
  suffix: pass 1 + [k more image spans] + ANSWER_CUE, token for token: the second images come after the
         assistant cue, and all of pass 1 is the shared prefix (kept for comparison).
Plan.reuse is the shared prefix's length (the longest common prefix of the two token lists): the fast loop's pass 1
stops there in loop mode (adaptive runs it to its cue, then drops those columns), and pass2_ids[reuse:] is
prefilled on top of that cache; in a batch, a row whose prefix ends before the widest one masks its pass-1 columns
past its own (edgevr.driver.layout). The k new spans hold the re-encoded images, in order (or, for
`duplicate_image`, the k originals again). `no_original` is the one layout that shares nothing: pass 2 is pass
1's tokens with the k re-encoded images in its k image spans (in both layouts).
Each image i is re-encoded with the hint from z_i, the LLM's last-layer states at pass 1's span i (for the
`self_hint` control, z_i is image i's own encoding: the same layout and reasoner with no language feedback).

A Video (Qwen2.5-VL only) is one entry of the k: T frames of one size in one span, merged in temporal patches
of 2 frames (an odd T repeats the last frame), so the span's grid is (ceil(T/2), h, w) and each of its tokens
covers a 2x2 block of patches of one temporal patch; it is re-encoded as a whole with its hint. A prompt holds
images or one video, not both. In the loop's own ids the span's placeholders are the image token (every
placeholder's embedding is replaced by a vision feature, so the id never reaches the LLM); the video's temporal
positions are spaced as transformers spaces a video's (edgevr.index.mrope_positions), and the naive reference
feeds transformers the real video inputs (`<|video_pad|>`, pixel_values_videos, video_grid_thw,
second_per_grid_ts).
"""

from __future__ import annotations

from dataclasses import dataclass

from edgevr.errors import EdgevrError

MODES = ("baseline", "naive", "loop", "adaptive")
ORDERS = ("image_first", "prompt_first")
ABLATIONS = ("duplicate_image", "no_original", "no_mlp", "self_hint")
PASS2_LAYOUTS = ("user_turn", "suffix")
ANSWER_CUE = "\n"  # what ends the suffix layout's pass 2
ORIGINAL, REENCODED = "original", "reencoded"


@dataclass
class Video:
    """Frames (PIL images) given to the model as one video, sampled at fps frames per second."""

    frames: list
    fps: float = 2.0

    def __post_init__(self):
        if len(self.frames) < 2:
            raise EdgevrError(f"a video needs at least 2 frames, got {len(self.frames)}")
        if len({f.size for f in self.frames}) > 1:
            raise EdgevrError("the frames of a video must all have one size, got "
                              + ", ".join(sorted({f"{w}x{h}" for w, h in (f.size for f in self.frames)})))
        if not self.fps > 0:
            raise EdgevrError(f"a video's fps must be > 0, got {self.fps}")


@dataclass
class Plan:
    pass1_ids: list[int]
    pass2_ids: list[int] | None  # None for the baseline (one pass)
    pass2_images: list[str]  # what fills each image span of pass 2, in order (k or 2k entries)
    needs_reasoner: bool
    reuse: int  # pass2_ids[:reuse] == pass1_ids[:reuse] with the same images: pass 1's cache there serves pass 2
    self_hint: bool = False  # the self_hint control: z is the image's own encoding, not the LLM's states (no language)

    @property
    def prefix_reuse(self) -> bool:
        return self.reuse > 0

    @property
    def suffix_ids(self) -> list[int]:
        return self.pass2_ids[self.reuse:]


def frames(images) -> list:
    """One sample's images as a list: a single image, or a sequence of k."""
    return list(images) if isinstance(images, (list, tuple)) else [images]


def expand_images(text: str, placeholder: str, image_span, images) -> str:
    """Replace each image placeholder of a rendered chat template by the image's full token span."""
    parts = text.split(placeholder)
    if len(parts) - 1 != len(images):
        raise EdgevrError(f"prompt has {len(parts) - 1} image placeholders for {len(images)} images")
    out = parts[0]
    for img, rest in zip(images, parts[1:]):
        out += image_span(img.n_tokens) + rest
    return out


_SENTINEL = "\ue000edgevr-user-text\ue001"  # private-use code points: never in a template or a user's text


def _prompt_ids(bb, prompt: str, images: list, order: str) -> list[int]:
    """The chat template over the images and the question, tokenized so that the user's text stays text: a
    special token written in the question (`<|image_pad|>`, `<|im_end|>`, `<end_of_turn>`, ...) is tokenized
    as its characters, never as a control token. The text's place in the rendered template is found with a
    sentinel; the template's own transformation of the text (e.g. Gemma's `trim`) is kept."""
    if _SENTINEL in prompt:
        raise EdgevrError("the prompt contains a reserved character (U+E000)")

    def render(text: str) -> str:
        content = [{"type": "image"} for _ in images]
        part = {"type": "text", "text": text}
        return bb.chat_prompt(content + [part] if order == "image_first" else [part] + content)

    marked, real = render(_SENTINEL), render(prompt)
    if marked.count(_SENTINEL) != 1:
        raise EdgevrError("the chat template does not place the question exactly once")
    head, tail = marked.split(_SENTINEL)
    if not (real.startswith(head) and real.endswith(tail)) or len(real) < len(head) + len(tail):
        raise EdgevrError("the chat template changes around the question; cannot tokenize it safely")
    text = real[len(head):len(real) - len(tail)]
    n_head = head.count(bb.placeholder)
    head = expand_images(head, bb.placeholder, bb.image_span, images[:n_head])
    tail = expand_images(tail, bb.placeholder, bb.image_span, images[n_head:])
    return bb.encode_text(head) + bb.encode_user_text(text) + bb.encode_text(tail)


def check_context(plan: Plan, max_new_tokens: int, limit: int | None, pass2: bool) -> None:
    """The longest pass this call runs (pass 2 where it may run) + the answer must fit the model's context."""
    if limit is None:
        return
    n = len(plan.pass2_ids) if pass2 and plan.pass2_ids is not None else len(plan.pass1_ids)
    if n + max_new_tokens > limit:
        what = "pass 2 (the prompt with its images twice)" if pass2 and plan.pass2_ids is not None else "the prompt"
        raise EdgevrError(f"the request does not fit the model's context: {what} is {n} tokens and "
                          f"{max_new_tokens} new tokens make {n + max_new_tokens} > {limit}; shorten the prompt or "
                          f"ask for fewer tokens")


def common_prefix(a: list[int], b: list[int]) -> int:
    n = 0
    for x, y in zip(a, b):
        if x != y:
            break
        n += 1
    return n


def check_layout(pass2_layout: str) -> str:
    if pass2_layout not in PASS2_LAYOUTS:
        raise EdgevrError(f"unknown pass-2 layout {pass2_layout!r}; use one of {', '.join(PASS2_LAYOUTS)}")
    return pass2_layout


def build_plan(bb, prompt: str, images, order: str = "image_first", ablation: str | None = None,
               baseline: bool = False, pass2_layout: str = "user_turn", pass1_prompt: str | None = None) -> Plan:
    """`bb` is the text side of a model: chat_prompt, placeholder, image_span, encode_text, encode_user_text
    (special tokens as plain text) and max_positions (the torch Backbone, or the deploy runtime's Text). `images`: one image or a list of k, each
    needing only `.n_tokens`. pass1_prompt: what pass 1 reads instead of `prompt` (the mismatched-question
    control: the hint comes from another question; pass 2 and the answer are `prompt`'s)."""
    images = frames(images)
    if not images:
        raise EdgevrError("a prompt needs at least one image")
    if len(images) > 1 and any(getattr(im, "is_video", False) for im in images):
        raise EdgevrError("a prompt holds images or one video, not both (nor two videos)")
    if not prompt or not prompt.strip():
        raise EdgevrError("the prompt is empty")
    if order not in ORDERS:
        raise EdgevrError(f"unknown order {order!r}; use one of {', '.join(ORDERS)}")
    if ablation is not None and ablation not in ABLATIONS:
        raise EdgevrError(f"unknown ablation {ablation!r}; use one of {', '.join(ABLATIONS)}")
    check_layout(pass2_layout)
    if pass1_prompt is not None:
        if not isinstance(pass1_prompt, str) or not pass1_prompt.strip():
            raise EdgevrError("the pass-1 prompt is empty")
        if baseline or pass2_layout == "suffix" or ablation in ("duplicate_image", "self_hint"):
            raise EdgevrError("a separate pass-1 prompt needs the loop's second pass in the user-turn layout, with a "
                              "hint from pass 1 (not the baseline, the suffix layout, duplicate_image or self_hint)")
    asked = _prompt_ids(bb, prompt, images, order)
    pass1 = asked if pass1_prompt is None else _prompt_ids(bb, pass1_prompt, images, order)
    if pass2_layout == "suffix":
        pass2 = pass1 + bb.encode_text("".join(bb.image_span(im.n_tokens) for im in images) + ANSWER_CUE)
    else:
        pass2 = _prompt_ids(bb, prompt, images + images, order)
    limit = bb.max_positions
    if limit is not None and len(pass2) > limit:
        what = "the image" if len(images) == 1 else f"{len(images)} images"
        raise EdgevrError(f"the prompt is too long: {len(pass1)} tokens with {what}, the model's context is "
                          f"{limit} and the loop needs room for {len(pass2) - len(pass1)} more (the re-encoded "
                          f"images)")
    if limit is not None and len(pass1) > limit:
        raise EdgevrError(f"the pass-1 prompt is too long: {len(pass1)} tokens, the model's context is {limit}")
    if baseline:
        return Plan(pass1, None, [], needs_reasoner=False, reuse=len(pass1))
    k = len(images)
    if ablation == "no_original":
        return Plan(pass1, list(asked), [REENCODED] * k, needs_reasoner=True, reuse=0)
    second = ORIGINAL if ablation == "duplicate_image" else REENCODED
    return Plan(pass1, pass2, [ORIGINAL] * k + [second] * k, needs_reasoner=second == REENCODED,
                reuse=common_prefix(pass1, pass2), self_hint=ablation == "self_hint")
