"""The one definition of the two-pass token sequence.

pass 1 = the plain model's prompt: the chat template over [image, question] (image_first) or
         [question, image] (prompt_first), ending with the generation prompt.
pass 2 = pass 1 + [second image span] + ANSWER_CUE, token for token, so pass 1's KV cache is an exact
         prefix of pass 2. The second span is filled with the re-encoded image (or, for `duplicate_image`,
         the original again). `no_original` is the one layout that breaks the prefix: pass 2 is pass 1's
         tokens with the re-encoded image in the only image span.
"""

from __future__ import annotations

from dataclasses import dataclass

from edgevr.errors import EdgevrError

MODES = ("baseline", "naive", "loop", "adaptive")
ORDERS = ("image_first", "prompt_first")
ABLATIONS = ("duplicate_image", "no_original", "no_mlp")
ANSWER_CUE = "\n"
ORIGINAL, REENCODED = "original", "reencoded"


@dataclass
class Plan:
    pass1_ids: list[int]
    pass2_ids: list[int] | None  # None for the baseline (one pass)
    pass2_images: list[str]  # what fills each image span of pass 2, in order
    needs_reasoner: bool
    prefix_reuse: bool  # pass2_ids[:len(pass1_ids)] == pass1_ids and pass 1's images are unchanged

    @property
    def suffix_ids(self) -> list[int]:
        return self.pass2_ids[len(self.pass1_ids):]


def expand_images(text: str, placeholder: str, image_span, images) -> str:
    """Replace each image placeholder of a rendered chat template by the image's full token span."""
    parts = text.split(placeholder)
    if len(parts) - 1 != len(images):
        raise EdgevrError(f"prompt has {len(parts) - 1} image placeholders for {len(images)} images")
    out = parts[0]
    for img, rest in zip(images, parts[1:]):
        out += image_span(img.n_tokens) + rest
    return out


def build_plan(bb, prompt: str, image, order: str = "image_first", ablation: str | None = None,
               baseline: bool = False) -> Plan:
    """`bb` is the text side of a model: chat_prompt, placeholder, image_span, encode_text and max_positions
    (the torch Backbone, or the deploy runtime's tokenizer-only Text). `image` needs only `.n_tokens`."""
    if not prompt or not prompt.strip():
        raise EdgevrError("the prompt is empty")
    if order not in ORDERS:
        raise EdgevrError(f"unknown order {order!r}; use one of {', '.join(ORDERS)}")
    if ablation is not None and ablation not in ABLATIONS:
        raise EdgevrError(f"unknown ablation {ablation!r}; use one of {', '.join(ABLATIONS)}")
    content = [{"type": "image"}, {"type": "text", "text": prompt}]
    if order == "prompt_first":
        content.reverse()
    pass1 = bb.encode_text(expand_images(bb.chat_prompt(content), bb.placeholder, bb.image_span, [image]))
    limit = bb.max_positions
    if limit is not None and 2 * len(pass1) > limit:
        raise EdgevrError(f"the prompt is too long: {len(pass1)} tokens with the image, the model's context "
                          f"is {limit} and the loop needs room for a second image")
    if baseline:
        return Plan(pass1, None, [], needs_reasoner=False, prefix_reuse=True)
    if ablation == "no_original":
        return Plan(pass1, list(pass1), [REENCODED], needs_reasoner=True, prefix_reuse=False)
    suffix = bb.encode_text(bb.image_span(image.n_tokens) + ANSWER_CUE)
    second = ORIGINAL if ablation == "duplicate_image" else REENCODED
    return Plan(pass1, pass1 + suffix, [ORIGINAL, second], needs_reasoner=second == REENCODED,
                prefix_reuse=True)
