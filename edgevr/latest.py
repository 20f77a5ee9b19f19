"""Latest-frame-wins: one slot holding the newest frame of a camera stream. A frame that is replaced before anyone
took it is dropped and counted, never queued, so a consumer slower than the camera always works on "now" and
holds one frame whatever the frame rate. The dora node and the server's stream endpoint both keep their frames
here. Thread-safe; torch-free."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class Frame:
    value: Any  # what the source delivered (encoded bytes, an Arrow array, ...), decoded by whoever takes it
    meta: dict = field(default_factory=dict)
    seq: int = 0  # 1 for the stream's first frame, counting every frame received
    received: float = 0.0  # time.perf_counter() at arrival


class LatestFrame:
    def __init__(self):
        self._lock = threading.Lock()
        self._frame: Frame | None = None
        self._fresh = False  # the newest frame has not been taken yet
        self.received = self.dropped = self.taken = 0

    def put(self, value, meta: dict | None = None) -> Frame:
        with self._lock:
            self.received += 1
            if self._fresh:
                self.dropped += 1
            self._frame = Frame(value, dict(meta or {}), self.received, time.perf_counter())
            self._fresh = True
            return self._frame

    def take(self) -> Frame | None:
        """The newest frame (None before the first), now counted as taken; taking it again counts once."""
        with self._lock:
            if self._fresh:
                self.taken += 1
                self._fresh = False
            return self._frame

    @property
    def newest(self) -> Frame | None:
        return self._frame

    @property
    def fresh(self) -> bool:
        """Whether the newest frame is still waiting to be taken."""
        return self._fresh

    def stats(self) -> dict:
        """received = dropped + taken + (1 while the newest is fresh)."""
        with self._lock:
            return dict(received=self.received, dropped=self.dropped, taken=self.taken, fresh=int(self._fresh))
