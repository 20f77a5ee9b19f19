"""An exact frame cache: what a frame costs that does not depend on the question, kept for the next question
about the same frame. Keyed by the decoded image's content hash (and, for pass 1's prefix, its token ids), a
bounded LRU in bytes; max_bytes 0 disables it. Thread-safe. Torch-free."""

from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict


def image_digest(image) -> str:
    """Content hash of a decoded PIL image (mode, size and pixels), or of a video's frames and fps."""
    h = hashlib.blake2b(digest_size=16)
    if hasattr(image, "frames"):
        h.update(f"video:{image.fps!r}:".encode())
        for f in image.frames:
            h.update(image_digest(f).encode())
        return h.hexdigest()
    h.update(f"{image.mode}:{image.size[0]}x{image.size[1]}:".encode())
    h.update(image.tobytes())
    return h.hexdigest()


def sizeof(obj, _seen=None) -> int:
    """Bytes held by arrays/tensors inside obj (numpy arrays and torch tensors both have .nbytes), walking
    dicts, sequences and plain objects such as transformers' cache layers."""
    seen = set() if _seen is None else _seen
    if id(obj) in seen or obj is None or isinstance(obj, (str, bytes, int, float, bool)):
        return 0
    seen.add(id(obj))
    n = getattr(obj, "nbytes", None)
    if isinstance(n, int):
        return n
    if isinstance(obj, dict):
        return sum(sizeof(v, seen) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return sum(sizeof(v, seen) for v in obj)
    if hasattr(obj, "__dict__"):
        return sum(sizeof(v, seen) for v in vars(obj).values())
    return 0


class FrameCache:
    def __init__(self, max_bytes: int):
        if max_bytes < 0:
            raise ValueError("max_bytes must be >= 0")
        self.max_bytes = int(max_bytes)
        self._items: OrderedDict = OrderedDict()  # key -> [value, nbytes]
        self._lock = threading.Lock()
        self.hits = self.misses = self.evictions = self.bytes = 0

    @classmethod
    def from_mb(cls, mb: float) -> "FrameCache | None":
        return cls(int(mb * 2 ** 20)) if mb > 0 else None

    def __len__(self) -> int:
        return len(self._items)

    def get(self, key):
        with self._lock:
            item = self._items.get(key)
            if item is None:
                self.misses += 1
                return None
            self._items.move_to_end(key)
            self.hits += 1
            return item[0]

    def put(self, key, value, nbytes: int | None = None) -> None:
        n = sizeof(value) if nbytes is None else int(nbytes)
        with self._lock:
            if key in self._items:
                self.bytes -= self._items.pop(key)[1]
            if n > self.max_bytes:
                return
            self._items[key] = [value, n]
            self.bytes += n
            self._evict()

    def add_bytes(self, key, n: int) -> None:
        """An entry grew (e.g. a lazily computed part was added to it)."""
        with self._lock:
            if key in self._items:
                self._items[key][1] += n
                self.bytes += n
                self._evict()

    def get_or_make(self, key, make):
        value = self.get(key)
        if value is None:
            value = make()
            self.put(key, value)
        return value

    def _evict(self) -> None:
        while self.bytes > self.max_bytes and self._items:
            _, (_, n) = self._items.popitem(last=False)
            self.bytes -= n
            self.evictions += 1

    def stats(self) -> dict:
        return dict(hits=self.hits, misses=self.misses, evictions=self.evictions, bytes=self.bytes,
                    entries=len(self._items), max_bytes=self.max_bytes)
