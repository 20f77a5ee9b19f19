"""What the torch decode step's fast paths (edgevr.nativestep, edgevr.compiled) share: the first step checked
against the eager step on the same cache, and the one line that turns a path off."""

from __future__ import annotations

import logging

log = logging.getLogger("edgevr")


class FastStep:
    """Subclasses set `kind` (the --decode value) and call finish() with their logits for column n."""

    kind = ""

    def __init__(self, bb, eager, check: bool = True):
        self.bb, self.eager = bb, eager
        self.failed: str | None = None  # why it decodes eagerly, once it does
        self.calls = 0  # steps the fast path answered
        self.checked = not check

    def finish(self, seq, tokens, cache, logits, n: int, tol: float):
        """The step's (logits, cache): the first time, the eager step on the same cache (it rewrites column n and
        advances the cache) decides -- beyond tol (relative to max(1, max |logit|)) the path turns itself off."""
        self.calls += 1
        if not self.checked:
            ref, cache = self.eager(seq, tokens, cache)
            self.checked = True
            dev = float((logits - ref).abs().max()) / max(1.0, float(ref.abs().max()))
            if not dev <= tol:
                self.give_up(f"its first step differs from the eager step by {dev:.2e} (relative)")
                return ref, cache
            return logits, cache
        for la in cache.layers:
            la._n = n + 1
        return logits, cache

    def give_up(self, why: str) -> None:
        self.failed = why
        log.warning(f"edgevr: --decode {self.kind} is off for {self.bb.name or self.bb.kind}: {why}; decoding eagerly")
