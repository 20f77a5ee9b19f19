"""The text side of a model without transformers: the chat template rendered with jinja2 the way
transformers renders it and the tokenizer.json through `tokenizers`, fed to edgevr.sequence.build_plan
(the one definition of the two-pass sequence, torch-free)."""

from __future__ import annotations

import json
from datetime import datetime
from types import SimpleNamespace

import jinja2
import jinja2.ext
from jinja2.sandbox import ImmutableSandboxedEnvironment
from tokenizers import Tokenizer

from edgevr.errors import EdgevrError
from edgevr.sequence import Plan, build_plan
from edgevr.textstream import TextStream


def _raise(message):
    raise jinja2.exceptions.TemplateError(message)


def compile_template(source: str) -> jinja2.Template:
    env = ImmutableSandboxedEnvironment(trim_blocks=True, lstrip_blocks=True, extensions=[jinja2.ext.loopcontrols])
    env.filters["tojson"] = lambda x, ensure_ascii=False, indent=None, separators=None, sort_keys=False: json.dumps(
        x, ensure_ascii=ensure_ascii, indent=indent, separators=separators, sort_keys=sort_keys)
    env.globals.update(raise_exception=_raise, strftime_now=lambda f: datetime.now().strftime(f), dict=dict,
                       namespace=jinja2.utils.Namespace)
    return env.from_string(source)


class Text:
    """`seq` is the manifest's sequence section: placeholder, span pieces, cue, template variables."""

    def __init__(self, tokenizer_json: str, template: str, seq: dict):
        self.tokenizer_json = tokenizer_json  # what llguidance builds its tokenizer from (edgevr.constraint)
        self.tok = Tokenizer.from_str(tokenizer_json)
        self.user_tok = Tokenizer.from_str(tokenizer_json)
        self.user_tok.encode_special_tokens = True  # a user's text: special tokens stay characters
        self.template = compile_template(template)
        self.seq = seq

    def check(self, image_token_id: int) -> None:
        """At load: the template renders an image and a question, and the image token is the tokenizer's
        `image_token_id` (one line each when not)."""
        try:
            self.chat_prompt([{"type": "image"}, {"type": "text", "text": "Q?"}])
        except Exception as e:  # whatever a template raises (jinja2 errors, its own raise_exception, ...)
            raise EdgevrError(f"chat_template.jinja does not render: {type(e).__name__}: "
                              f"{' '.join(str(e).split())[:200]}") from None
        got = self.encode(self.seq["image_token"])
        if got != [image_token_id]:
            raise EdgevrError(f"backbone.image_token_id {image_token_id} is not the tokenizer's id of "
                              f"{self.seq['image_token']!r} ({got})")

    def encode(self, text: str) -> list[int]:
        return self.tok.encode(text, add_special_tokens=False).ids

    def encode_user_text(self, text: str) -> list[int]:
        return self.user_tok.encode(text, add_special_tokens=False).ids

    def decode(self, ids: list[int]) -> str:
        return self.tok.decode(ids, skip_special_tokens=True).strip()

    def decode_stream(self) -> TextStream:
        return TextStream(self.tok)

    def span(self, n_tokens: int) -> str:
        s = self.seq
        return s["span_prefix"] + s["image_token"] * n_tokens + s["span_suffix"]

    def chat_prompt(self, content: list[dict]) -> str:
        msgs = [{"role": "user", "content": content}]
        return self.template.render(messages=msgs, add_generation_prompt=True, **self.seq["template_vars"])

    # the text-side interface edgevr.sequence.build_plan reads
    encode_text = encode
    image_span = span

    @property
    def max_positions(self) -> int | None:
        return self.seq.get("max_positions")

    @property
    def placeholder(self) -> str:
        return self.seq["placeholder"]

    def plan(self, prompt: str, n_tokens, order: str = "image_first", ablation: str | None = None,
             baseline: bool = False, pass2_layout: str = "user_turn") -> Plan:
        """n_tokens: one image's token count, or a list of k."""
        counts = n_tokens if isinstance(n_tokens, (list, tuple)) else [n_tokens]
        return build_plan(self, prompt, [SimpleNamespace(n_tokens=n) for n in counts], order, ablation, baseline,
                          pass2_layout)
