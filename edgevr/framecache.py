"""An exact frame cache: what a frame costs that does not depend on the question, kept for the next question
about the same frame. Two kinds of entries: a FrameEntry per image (its preprocessed pixels and vision
embeddings, keyed by the decoded image's content hash) and a PrefixEntry per pass-1 prefix (keyed by the images'
hashes and the prefix's token ids), both within the Scope of the engine that made them (the weights that encoded the
frame; for pass 1's prefix also the reasoner's weights, order, ablation and layout). A bounded LRU in bytes (each entry sized by the backend that made it);
max_bytes 0 disables it. A request checks an entry out (pinned: never evicted while in use), fills what it lacks,
and commits it once with its size. Thread-safe. Torch-free."""

from __future__ import annotations

import hashlib
import itertools
import threading
import weakref
from collections import Counter, OrderedDict
from dataclasses import dataclass
from typing import Any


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


_tokens: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()
_token_ids = itertools.count(1)
_token_lock = threading.Lock()


def instance_token(obj) -> str:
    """A name for one loaded object (a backbone, an artifact's backend) that no other object of this process ever
    gets (id() is reused once an object is freed; a cache may outlive the engine)."""
    with _token_lock:
        if obj not in _tokens:
            _tokens[obj] = f"{type(obj).__name__}#{next(_token_ids)}"
        return _tokens[obj]


def bytes_digest(chunks) -> str:
    """Content hash of a sequence of (name, bytes) pairs: a reasoner's weights, whatever holds them."""
    h = hashlib.blake2b(digest_size=16)
    for name, data in chunks:
        h.update(f"{name}:{len(data)}:".encode())
        h.update(data)
    return h.hexdigest()


@dataclass(frozen=True)
class Scope:
    """Whose work a cache entry is: `vision` names the weights that preprocess and encode a frame, `reasoner`
    the hint's weights (None: no reasoner). The driver adds its order, ablation and pass-2 layout."""

    vision: str | None = None
    reasoner: str | None = None


def total_bytes(x, leaf) -> int:
    """Bytes of x: 0 for None, lists, tuples and dicts summed, anything else leaf(x) (a backend's own count)."""
    if x is None:
        return 0
    if isinstance(x, (list, tuple)):
        return sum(total_bytes(v, leaf) for v in x)
    if isinstance(x, dict):
        return sum(total_bytes(v, leaf) for v in x.values())
    return leaf(x)


@dataclass
class FrameEntry:
    """One image's question-independent work: its preprocessed input and its vision embeddings."""

    pixels: Any = None
    vision: Any = None

    def nbytes(self, size) -> int:
        return total_bytes([self.pixels, self.vision], size)


@dataclass
class PrefixEntry:
    """Pass 1's question-independent prefix on one sample's frames (image_first, one sample, no LoRA): z per
    image, pass 1's cache up to the end of the last image span (forked for each use), and the re-encoded images,
    made on their first use."""

    z: list
    cache: Any
    reencoded: list | None = None

    def nbytes(self, size) -> int:
        return total_bytes([self.z, self.cache, self.reencoded], size)


class FrameCache:
    def __init__(self, max_bytes: int):
        if max_bytes < 0:
            raise ValueError("max_bytes must be >= 0")
        self.max_bytes = int(max_bytes)
        self._items: OrderedDict = OrderedDict()  # key -> [value, nbytes]
        self._pins: Counter = Counter()  # key -> requests holding it
        self._lock = threading.Lock()
        self.hits = self.misses = self.evictions = self.bytes = 0

    @classmethod
    def from_mb(cls, mb: float) -> "FrameCache | None":
        return cls(int(mb * 2 ** 20)) if mb > 0 else None

    def __len__(self) -> int:
        return len(self._items)

    def checkout(self, key, make):
        """(entry, hit): the entry under key, or make() on a miss; pinned until commit(key, ...) or release(key)."""
        with self._lock:
            item = self._items.get(key)
            if item is None:
                self.misses += 1
            else:
                self._items.move_to_end(key)
                self.hits += 1
            self._pins[key] += 1
        return (make(), False) if item is None else (item[0], True)

    def commit(self, key, entry, nbytes: int) -> None:
        """Stores entry under key at its current size and unpins it; an entry larger than the cache is dropped."""
        with self._lock:
            self._unpin(key)
            self._store(key, entry, nbytes)

    def release(self, key) -> None:
        """Unpins without storing (the request failed: what it made is not kept)."""
        with self._lock:
            self._unpin(key)
            self._evict()

    def get(self, key):
        """The value stored under key (now the most recently used), or None; counted as a hit or a miss."""
        with self._lock:
            item = self._items.get(key)
            if item is None:
                self.misses += 1
                return None
            self._items.move_to_end(key)
            self.hits += 1
            return item[0]

    def put(self, key, value, nbytes: int) -> bool:
        """Stores a whole value (replacing key's); False when it is larger than the cache (nothing stored)."""
        with self._lock:
            self._store(key, value, nbytes)
            return key in self._items

    def discard(self, key) -> bool:
        with self._lock:
            item = self._items.pop(key, None)
            if item is not None:
                self.bytes -= item[1]
            return item is not None

    def _store(self, key, entry, nbytes: int) -> None:
        if key in self._items:
            self.bytes -= self._items.pop(key)[1]
        if nbytes <= self.max_bytes:
            self._items[key] = [entry, int(nbytes)]
            self.bytes += int(nbytes)
        self._evict()

    def _unpin(self, key) -> None:
        self._pins[key] -= 1
        if self._pins[key] <= 0:
            del self._pins[key]

    def _evict(self) -> None:
        """Least recently used first, skipping pinned entries (the cache may exceed max_bytes only by those)."""
        for key in list(self._items):
            if self.bytes <= self.max_bytes:
                return
            if key not in self._pins:
                self.bytes -= self._items.pop(key)[1]
                self.evictions += 1

    def stats(self) -> dict:
        with self._lock:
            return dict(hits=self.hits, misses=self.misses, evictions=self.evictions, bytes=self.bytes,
                        entries=len(self._items), pinned=len(self._pins), max_bytes=self.max_bytes)
