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
    spans: list = field(default_factory=list)  # (stage, start_ms, end_ms) per entry, on perf_counter's clock
    cache_hit: bool = False  # the frame cache served this image's question-independent work


class Stopwatch:
    """Milliseconds per named stage, summed over repeated entries, and every entry as a span.
    `sync` (e.g. torch.cuda.synchronize) runs before each clock read, so device work is counted."""

    def __init__(self, sync=None):
        self.ms: dict[str, float] = {}
        self.spans: list[tuple[str, float, float]] = []
        self.sync = sync

    def now(self) -> float:
        if self.sync is not None:
            self.sync()
        return time.perf_counter() * 1e3

    @contextmanager
    def __call__(self, stage: str):
        t = self.now()
        try:
            yield
        finally:
            e = self.now()
            self.ms[stage] = self.ms.get(stage, 0.0) + (e - t)
            self.spans.append((stage, t, e))
