"""The two-pass token sequence without transformers: the chat template rendered with jinja2 the way
transformers renders it, the tokenizer.json through `tokenizers`, and the same layout as
edgevr.sequence.build_plan (pass 2 = pass 1 + image span + cue)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from datetime import datetime

import jinja2
import jinja2.ext
from jinja2.sandbox import ImmutableSandboxedEnvironment
from tokenizers import Tokenizer

from edgevr.errors import EdgevrError

ORDERS = ("image_first", "prompt_first")
ORIGINAL, REENCODED = "original", "reencoded"


def _raise(message):
    raise jinja2.exceptions.TemplateError(message)


def compile_template(source: str) -> jinja2.Template:
    env = ImmutableSandboxedEnvironment(trim_blocks=True, lstrip_blocks=True, extensions=[jinja2.ext.loopcontrols])
    env.filters["tojson"] = lambda x, ensure_ascii=False, indent=None, separators=None, sort_keys=False: json.dumps(
        x, ensure_ascii=ensure_ascii, indent=indent, separators=separators, sort_keys=sort_keys)
    env.globals.update(raise_exception=_raise, strftime_now=lambda f: datetime.now().strftime(f), dict=dict,
                       namespace=jinja2.utils.Namespace)
    return env.from_string(source)


@dataclass
class Plan:
    pass1_ids: list[int]
    pass2_ids: list[int] | None
    pass2_images: list[str]
    needs_reasoner: bool
    prefix_reuse: bool

    @property
    def suffix_ids(self) -> list[int]:
        return self.pass2_ids[len(self.pass1_ids):]


class Text:
    """`seq` is the manifest's sequence section: placeholder, span pieces, cue, template variables."""

    def __init__(self, tokenizer_json: str, template: str, seq: dict):
        self.tok = Tokenizer.from_str(tokenizer_json)
        self.template = compile_template(template)
        self.seq = seq

    def encode(self, text: str) -> list[int]:
        return self.tok.encode(text, add_special_tokens=False).ids

    def decode(self, ids: list[int]) -> str:
        return self.tok.decode(ids, skip_special_tokens=True).strip()

    def span(self, n_tokens: int) -> str:
        s = self.seq
        return s["span_prefix"] + s["image_token"] * n_tokens + s["span_suffix"]

    def chat_prompt(self, content: list[dict]) -> str:
        msgs = [{"role": "user", "content": content}]
        return self.template.render(messages=msgs, add_generation_prompt=True, **self.seq["template_vars"])

    def plan(self, prompt: str, n_tokens: int, order: str = "image_first", ablation: str | None = None,
             baseline: bool = False) -> Plan:
        """edgevr.sequence.build_plan, token for token."""
        if not prompt or not prompt.strip():
            raise EdgevrError("the prompt is empty")
        if order not in ORDERS:
            raise EdgevrError(f"unknown order {order!r}; use one of {', '.join(ORDERS)}")
        content = [{"type": "image"}, {"type": "text", "text": prompt}]
        if order == "prompt_first":
            content.reverse()
        text = self.chat_prompt(content)
        parts = text.split(self.seq["placeholder"])
        if len(parts) != 2:
            raise EdgevrError(f"prompt has {len(parts) - 1} image placeholders for 1 image")
        pass1 = self.encode(parts[0] + self.span(n_tokens) + parts[1])
        limit = self.seq.get("max_positions")
        if limit is not None and 2 * len(pass1) > limit:
            raise EdgevrError(f"the prompt is too long: {len(pass1)} tokens with the image, the model's context "
                              f"is {limit} and the loop needs room for a second image")
        if baseline:
            return Plan(pass1, None, [], needs_reasoner=False, prefix_reuse=True)
        if ablation == "no_original":
            return Plan(pass1, list(pass1), [REENCODED], needs_reasoner=True, prefix_reuse=False)
        suffix = self.encode(self.span(n_tokens) + self.seq["cue"])
        second = ORIGINAL if ablation == "duplicate_image" else REENCODED
        return Plan(pass1, pass1 + suffix, [ORIGINAL, second], needs_reasoner=second == REENCODED, prefix_reuse=True)
