"""Incremental detokenization for streaming answers: tokenizers' DecodeStream (each step costs one token, not the
whole answer again), with the answer's whitespace rule (the full answer is decode(tokens).strip()). Torch-free."""

from __future__ import annotations

import contextlib

from tokenizers.decoders import DecodeStream


class TextStream:
    """step(token) -> the new answer text ("" while a character or a word is incomplete). The pieces concatenate
    to decode(tokens).strip(): leading whitespace is dropped, trailing whitespace held until text follows it."""

    def __init__(self, tokenizer, lock=None):
        self._tok, self._lock = tokenizer, lock or contextlib.nullcontext()
        self._ds = DecodeStream(skip_special_tokens=True)
        self._held, self.text = "", ""

    def step(self, token: int) -> str:
        with self._lock:
            piece = self._ds.step(self._tok, int(token))
        if not piece:
            return ""
        buf = self._held + piece
        if not self.text:
            buf = buf.lstrip()
        body = buf.rstrip()
        self._held = buf[len(body):]
        self.text += body
        return body
