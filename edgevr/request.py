"""One request to an engine, checked once when it is made: `run`, the Session behind serve and the dora node, and
the server's protocol build one, and what runs it does not check it again. The image is checked by the one image
gate (edgevr.datasets.check_size) where it is decoded. Torch-free."""

from __future__ import annotations

import math
from dataclasses import dataclass

from edgevr.constraint import Constraint
from edgevr.errors import EdgevrError
from edgevr.sequence import MODES


@dataclass(frozen=True)
class Request:
    prompt: str
    mode: str = "loop"
    tau: float = 0.9  # adaptive: answer from pass 1 when its first token's probability is above tau
    max_new_tokens: int = 32
    constraint: Constraint | None = None  # structured output (edgevr.constraint): checked when it was made
    pass1_prompt: str | None = None  # mode loop: what pass 1 reads instead of the prompt (a control, not a feature)

    def __post_init__(self):
        check_text(self.prompt, "the prompt")
        if self.mode not in MODES:
            raise EdgevrError(f"unknown mode {self.mode!r}; use one of {', '.join(MODES)}")
        tau = self.tau
        if not isinstance(tau, (int, float)) or isinstance(tau, bool) or not math.isfinite(tau) or not 0 <= tau <= 1:
            raise EdgevrError(f"tau must be a number in [0, 1], got {tau!r}")
        n = self.max_new_tokens
        if not isinstance(n, int) or isinstance(n, bool) or n < 1:
            raise EdgevrError(f"max_new_tokens must be a positive integer, got {n!r}")
        if self.constraint is not None and not isinstance(self.constraint, Constraint):
            raise EdgevrError(f"constraint must be an edgevr.constraint.Constraint, got {type(self.constraint).__name__}")
        if self.pass1_prompt is not None:
            check_text(self.pass1_prompt, "the pass-1 prompt")
            if self.mode not in ("loop", "naive"):
                raise EdgevrError(f"a separate pass-1 prompt needs mode loop (or naive), not {self.mode}")
        object.__setattr__(self, "tau", float(tau))


def check_text(text, what: str) -> None:
    if not isinstance(text, str) or not text.strip():
        raise EdgevrError(f"{what} is empty")
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        raise EdgevrError(f"{what} is not valid Unicode text (it holds a lone surrogate)") from None
