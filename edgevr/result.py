"""What an answer comes back as, from the torch runtime and the torch-free deploy runtime alike."""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass, field


@dataclass
class Result:
    tokens: list[int]
    answer: str
    mode: str
    timings_ms: dict = field(default_factory=dict)
    skipped_pass2: bool = False
    first_token_prob: float | None = None
    logits: list | None = None  # per generated token, (vocab,) fp32; only when asked for (keep_logits)


class Stopwatch:
    """Milliseconds per named stage, summed over repeated entries."""

    def __init__(self):
        self.ms: dict[str, float] = {}

    @contextmanager
    def __call__(self, stage: str):
        t = time.perf_counter()
        yield
        self.ms[stage] = self.ms.get(stage, 0.0) + (time.perf_counter() - t) * 1e3
