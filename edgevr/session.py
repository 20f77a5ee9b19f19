"""One in-process session: the model is loaded once and warmed up, then answers questions about frames for as
long as the process lives. `edgevr serve` (HTTP) and the dora-rs node are thin shells over it.

    s = Session.load("tiny-qwen2.5-vl")                    # or Session.load(backend="onnx", artifact="art/")
    a = s.answer(image, "Who wants help?", mode="loop")    # -> Answer (text, tokens, timings_ms, ...)
    for delta in (st := s.stream(image, "Who wants help?")):
        print(delta, end="")                               # text as it is decoded; st.answer at the end
    st.cancel()                                            # or from any thread: generation stops

Thread-safe: every call may come from any thread. The engine itself is driven by one worker thread that owns
it; calls are queued (at most `max_queue` waiting, beyond that QueueFull) and, on the torch backend, up to
`max_batch` waiting requests of the same layout (mode, image size, max_new_tokens) that arrive within
`batch_wait_ms` of each other run as one batch through the engine's batch path.

This module imports neither torch nor transformers: the onnx backend runs without them."""

from __future__ import annotations

import itertools
import math
import threading
import time
from collections import deque
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Callable, Iterator

from PIL import Image

from edgevr.constants import DEFAULT_MODEL
from edgevr.errors import EdgevrError
from edgevr.request import Request

BATCHABLE_MODES = ("baseline", "loop")  # adaptive and naive run sample by sample inside the engine anyway


class QueueFull(EdgevrError):
    """More requests are waiting than max_queue allows; retry after `retry_after` seconds."""

    def __init__(self, message: str, retry_after: int = 1):
        super().__init__(message)
        self.retry_after = retry_after


class Cancelled(EdgevrError):
    """The caller cancelled the request (or disconnected) before it finished."""


class RequestTimeout(EdgevrError):
    """The request did not finish within its timeout; its generation was stopped."""


MAX_PROMPT_BYTES = 256 * 1024  # a question to a robot is a few hundred bytes; refused above this before the queue


class SessionClosed(EdgevrError):
    """The session is closing or closed and takes no new requests."""


# --- images ---------------------------------------------------------------------------------------------------
def decode_image_bytes(data: bytes, what: str = "image") -> Image.Image:
    """An encoded image as RGB, exactly as `edgevr run` would load the same file."""
    from edgevr.datasets import decode_bytes

    return decode_bytes(data, what)


def to_image(x) -> Image.Image:
    """PIL image, encoded bytes, an (H, W, 3) uint8 array (RGB) or a file path -> an RGB PIL image, through the
    one image gate (edgevr.datasets.check_size)."""
    from edgevr.datasets import _to_rgb, check_size, load_image

    if isinstance(x, Image.Image):
        check_size(*x.size)
        return _to_rgb(x)
    if isinstance(x, (bytes, bytearray, memoryview)):
        return decode_image_bytes(bytes(x))
    if isinstance(x, (str, Path)):
        return load_image(x)
    if hasattr(x, "shape") and hasattr(x, "dtype"):
        if len(x.shape) != 3 or x.shape[2] != 3 or str(x.dtype) != "uint8":
            raise EdgevrError(f"an image array must be (H, W, 3) uint8 RGB, got {tuple(x.shape)} {x.dtype}")
        check_size(x.shape[1], x.shape[0], "image array")
        import numpy as np

        return Image.fromarray(np.ascontiguousarray(x), "RGB")
    raise EdgevrError(f"cannot use a {type(x).__name__} as an image")


# --- results --------------------------------------------------------------------------------------------------
@dataclass
class Answer:
    """One answer. timings_ms has the engine's stages plus `queue` (waiting for the engine) and `total`
    (submit to result, as the caller sees it)."""

    answer: str
    tokens: list[int]
    mode: str
    skipped_pass2: bool
    first_token_prob: float | None
    cache_hit: bool
    timings_ms: dict
    prompt_tokens: int
    finish_reason: str  # "stop" (an end-of-sequence token), "length" (max_new_tokens) or "cancelled"
    batch_size: int = 1
    result: object = field(default=None, repr=False)  # the engine's edgevr.result.Result

    @property
    def completion_tokens(self) -> int:
        return len(self.tokens)


class Job:
    """A queued request. `cancel()` from any thread: a waiting job is dropped, a running one stops at its
    next boundary: after pass 1, after the re-encode, or before its next decode step."""

    _ids = itertools.count(1)

    def __init__(self, image, request: Request, on_text=None, timeout=None):
        self.id = next(self._ids)
        self.image, self.request = image, request
        self.prompt, self.mode, self.tau, self.max_new_tokens = (request.prompt, request.mode, request.tau,
                                                                 request.max_new_tokens)
        self.on_text = on_text  # called (from the worker thread) with each new piece of answer text
        self.future: Future = Future()
        self.cancelled = threading.Event()
        self.t_submit = time.perf_counter()
        self.t_start: float | None = None
        self.deadline = None if timeout is None else self.t_submit + timeout
        self.tokens: list[int] = []
        self.emitted = ""
        self.stream = None  # a TextStream while the engine decodes this job with on_text set
        self.prompt_tokens = 0

    @property
    def key(self):
        return (self.mode, self.max_new_tokens, self.image.size)

    def cancel(self) -> None:
        self.cancelled.set()

    def expired(self) -> bool:
        return self.deadline is not None and time.perf_counter() > self.deadline

    def stopped(self) -> bool:
        return self.cancelled.is_set() or self.expired()

    def _on_token(self, token: int) -> None:
        self.tokens.append(int(token))
        if self.stream is not None:
            self._send(self.stream.step(token))

    def _finish_text(self, answer: str) -> None:
        """What the stream has not sent of the final answer (its pieces already concatenate to a prefix of it)."""
        if self.on_text is not None and answer.startswith(self.emitted):
            self._send(answer[len(self.emitted):])

    def _send(self, delta: str) -> None:
        if not delta or self.on_text is None:
            return
        self.emitted += delta
        try:
            self.on_text(delta)
        except Exception:  # a consumer that went away must not break the batch it shares
            self.cancel()


class Stream:
    """Iterator over answer text deltas; `answer` holds the Answer once iteration ends. Their concatenation is
    the answer's text. Leaving the loop early (or `cancel()`) cancels the generation."""

    _END = object()

    def __init__(self, session: "Session", image, prompt, mode, tau, max_new_tokens, timeout=None, constraint=None):
        self._q: deque = deque()
        self._cv = threading.Condition()
        self.answer: Answer | None = None
        self.job = session.submit(image, prompt, mode, tau, max_new_tokens, on_text=self._push, timeout=timeout,
                                  constraint=constraint)
        self.job.future.add_done_callback(lambda f: self._push(self._END))

    def _push(self, x) -> None:
        with self._cv:
            self._q.append(x)
            self._cv.notify()

    def cancel(self) -> None:
        self.job.cancel()

    def __iter__(self) -> Iterator[str]:
        try:
            while True:
                with self._cv:
                    while not self._q:
                        self._cv.wait()
                    x = self._q.popleft()
                if x is self._END:
                    self.answer = self.job.future.result()  # raises the job's error, if any
                    return
                yield x
        finally:
            if not self.job.future.done():
                self.job.cancel()


# --- the session ----------------------------------------------------------------------------------------------
class Session:
    def __init__(self, engine, backend: str = "torch", model_id: str = "edgevr", max_batch: int = 1,
                 batch_wait_ms: float = 5.0, max_queue: int = 64, frame_cache=None, warmup: bool = True,
                 max_prompt_bytes: int = MAX_PROMPT_BYTES, max_prompt_tokens: int | None = None, engine_lock=None):
        """max_prompt_bytes / max_prompt_tokens (None: the model's context): a longer question is refused in the
        caller's thread, before the queue (a request is tokenized and checked there, never on the engine's).
        engine_lock: held around each engine call (sessions whose engines share one backbone take turns)."""
        if max_batch < 1 or max_queue < 0 or batch_wait_ms < 0:
            raise EdgevrError("max_batch must be >= 1, max_queue and batch_wait_ms >= 0")
        if max_prompt_bytes < 1 or (max_prompt_tokens is not None and max_prompt_tokens < 1):
            raise EdgevrError("max_prompt_bytes and max_prompt_tokens must be >= 1")
        self.max_prompt_bytes, self.max_prompt_tokens = max_prompt_bytes, max_prompt_tokens
        self.engine, self.backend, self.model_id = engine, backend, model_id
        self.max_batch = max_batch if engine.batch_rows is None else min(max_batch, engine.batch_rows)
        self.batch_wait_ms, self.max_queue, self.frame_cache = batch_wait_ms, max_queue, frame_cache
        self.modes = engine.modes
        self.eos = engine.eos_ids
        self._n_tokens: dict = {}  # image size -> image tokens (every supported processor: a function of size)
        self._pending: deque[Job] = deque()
        self._cv = threading.Condition()
        self._running: list[Job] = []
        self._closing = False
        self._lock = threading.Lock()
        self._engine_lock = engine_lock if engine_lock is not None else threading.Lock()
        self.stats = dict(requests=0, errors=0, cancelled=0, rejected=0, batches=0, batched_requests=0,
                          cache_hits=0, tokens=0)
        self._latency_ewma: float | None = None
        self.ready = False
        self._worker = threading.Thread(target=self._work, name="edgevr-session", daemon=True)
        self._worker.start()
        if warmup:
            self.warmup()
        self.ready = True

    @classmethod
    def load(cls, model: str = DEFAULT_MODEL, reasoner: str | None = "auto", backend: str = "torch",
             artifact: str | None = None, dtype: str = "fp32", order: str = "image_first", ablation: str | None = None,
             quant: str = "none", seed: int = 0, device: str = "cpu", cache_mb: float = 0, max_batch: int = 1,
             batch_wait_ms: float = 5.0, max_queue: int = 64, warmup: bool = True, threads: int = 0,
             pass2_layout: str | None = None, max_prompt_bytes: int = MAX_PROMPT_BYTES,
             max_prompt_tokens: int | None = None, model_id: str | None = None, engine=None,
             engine_lock=None, decode: str = "eager") -> "Session":
        """Load a preset / checkpoint (torch) or an export artifact (onnx) once, and warm it up.
        threads > 0: the engine's intra-op threads (torch: process-wide torch.set_num_threads). engine (torch):
        an already loaded one whose backbone and frame cache this session's engine shares (another reasoner on the
        same model); model_id: the name it is served under (default: the model's)."""
        from edgevr.engine import EngineSpec, open_engine

        spec = EngineSpec(backend=backend, model=model, artifact=artifact, reasoner=reasoner, order=order,
                          ablation=ablation, pass2_layout=pass2_layout, dtype=dtype, quant=quant, seed=seed,
                          device=device, threads=threads, cache_mb=cache_mb, decode=decode)
        if engine is None:
            engine = open_engine(spec)
        else:
            if backend != "torch":
                raise EdgevrError("several reasoners share one backbone on the torch backend only (an artifact "
                                  "holds its own reasoner)")
            engine = open_engine(spec, bb=engine.bb, frame_cache=engine.frame_cache)
        model_id = model_id or Path(engine.describe()["model"]).name or str(model)
        return cls(engine, backend=backend, model_id=model_id, max_batch=max_batch, batch_wait_ms=batch_wait_ms,
                   max_queue=max_queue, frame_cache=engine.frame_cache, warmup=warmup,
                   max_prompt_bytes=max_prompt_bytes, max_prompt_tokens=max_prompt_tokens, engine_lock=engine_lock)

    # --- public ---------------------------------------------------------------------------------------------
    def warmup(self) -> None:
        """One short answer on a synthetic frame (first-call allocations, thread pools, lazy imports)."""
        import numpy as np

        img = Image.fromarray(np.random.RandomState(0).randint(0, 255, (224, 224, 3), dtype=np.uint8))
        mode = "loop" if self.engine.has_reasoner else "baseline"
        self.answer(img, "Describe the scene.", mode=mode, max_new_tokens=2)

    def submit(self, image, prompt: "str | Request", mode: str = "loop", tau: float = 0.9, max_new_tokens: int = 32,
               on_text: Callable[[str], None] | None = None, timeout: float | None = None, constraint=None) -> Job:
        """Queue one request and return at once; `job.future.result()` is its Answer. Raises QueueFull when
        max_queue requests are already waiting, EdgevrError on bad arguments. `prompt` may be a Request (already
        checked: mode, tau, max_new_tokens and the constraint come from it). constraint: an
        edgevr.constraint.Constraint the answer must satisfy (structured output)."""
        req = prompt if isinstance(prompt, Request) else Request(prompt, mode, tau, max_new_tokens, constraint)
        prompt, mode = req.prompt, req.mode
        if req.mode not in self.modes:
            raise EdgevrError(f"unknown mode {mode!r} for the {self.backend} backend; use one of {', '.join(self.modes)}")
        n_bytes = len(prompt.encode("utf-8"))
        if n_bytes > self.max_prompt_bytes:
            raise EdgevrError(f"the prompt is {n_bytes} bytes, more than this server's limit of "
                              f"{self.max_prompt_bytes} (--max-prompt-bytes)")
        job = Job(to_image(image), req, on_text, timeout)
        job.prompt_tokens = self._count_prompt(job)  # tokenized and checked here: never on the engine's thread
        with self._cv:
            if self._closing:
                raise SessionClosed("the session is shutting down")
            if len(self._pending) >= self.max_queue and (self._running or self._pending):
                self.stats["rejected"] += 1
                raise QueueFull(f"{len(self._pending)} requests are already waiting (max queue {self.max_queue})",
                                retry_after=self.retry_after())
            self._pending.append(job)
            self._cv.notify_all()
        return job

    def answer(self, image, prompt: str, mode: str = "loop", tau: float = 0.9, max_new_tokens: int = 32,
               timeout: float | None = None, constraint=None) -> Answer:
        job = self.submit(image, prompt, mode, tau, max_new_tokens, timeout=timeout, constraint=constraint)
        return self.wait(job, timeout)

    def answer_batch(self, images, prompts, mode: str = "loop", tau: float = 0.9, max_new_tokens: int = 32,
                     timeout: float | None = None, constraint=None) -> list[Answer]:
        """Several requests at once (the worker batches those with the same layout, up to max_batch)."""
        if isinstance(prompts, str):
            prompts = [prompts] * len(images)
        jobs = [self.submit(im, p, mode, tau, max_new_tokens, timeout=timeout, constraint=constraint)
                for im, p in zip(images, prompts)]
        return [self.wait(j, timeout) for j in jobs]

    def stream(self, image, prompt: str, mode: str = "loop", tau: float = 0.9, max_new_tokens: int = 32,
               timeout: float | None = None, constraint=None) -> Stream:
        return Stream(self, image, prompt, mode, tau, max_new_tokens, timeout, constraint)

    def wait(self, job: Job, timeout: float | None = None) -> Answer:
        try:
            return job.future.result(None if timeout is None else timeout + 1.0)
        except FutureTimeout:
            job.cancel()
            raise RequestTimeout(f"no answer within {timeout:g} s") from None

    def queue_depth(self) -> int:
        with self._cv:
            return len(self._pending)

    def in_flight(self) -> int:
        with self._cv:
            return len(self._pending) + len(self._running)

    def retry_after(self) -> int:
        """Seconds until a queue slot is likely free: the recent latency times the batches ahead."""
        per = self._latency_ewma or 1.0
        return max(1, math.ceil(per * (len(self._pending) + 1) / self.max_batch))

    def cache_bytes(self) -> int | None:
        return None if self.frame_cache is None else int(self.frame_cache.bytes)

    def close(self, drain: bool = True, timeout: float | None = None) -> None:
        """Stop taking requests; with drain, the ones already queued are answered first, else cancelled."""
        with self._cv:
            self._closing = True
            if not drain:
                for j in list(self._pending) + self._running:
                    j.cancel()
            self._cv.notify_all()
        self._worker.join(timeout)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # --- the worker -----------------------------------------------------------------------------------------
    def _work(self) -> None:
        while True:
            batch = self._next_batch()
            if batch is None:
                return
            try:
                self._execute(batch)
            finally:
                with self._cv:
                    self._running = []

    def _take_live(self) -> Job | None:
        """The first waiting job that is still wanted (cancelled/expired ones are finished here). Holds _cv."""
        while self._pending:
            j = self._pending.popleft()
            if self._finish_dropped(j):
                continue
            return j
        return None

    def _finish_dropped(self, j: Job) -> bool:
        if j.cancelled.is_set():
            self.stats["cancelled"] += 1
            j.future.set_exception(Cancelled("the request was cancelled"))
            return True
        if j.expired():
            self.stats["errors"] += 1
            j.future.set_exception(RequestTimeout("the request timed out while waiting in the queue"))
            return True
        return False

    def _next_batch(self) -> list[Job] | None:
        with self._cv:
            while True:
                job = self._take_live()
                if job is not None:
                    break
                if self._closing:
                    return None
                self._cv.wait()
            batch = [job]
            self._running = batch  # counted in flight while it waits for company
            if self.max_batch > 1 and job.mode in BATCHABLE_MODES:
                deadline = time.perf_counter() + self.batch_wait_ms / 1e3
                while len(batch) < self.max_batch:
                    for j in [j for j in self._pending if j.key == job.key]:
                        if len(batch) >= self.max_batch:
                            break
                        self._pending.remove(j)
                        if not self._finish_dropped(j):
                            batch.append(j)
                    left = deadline - time.perf_counter()
                    if len(batch) >= self.max_batch or left <= 0 or self._closing:
                        break
                    self._cv.wait(left)
            return batch

    def _count_prompt(self, job: Job) -> int:
        """Tokens of pass 1 (the plain prompt with its image span), after the checks of its length: the question's
        own tokens against max_prompt_tokens, and the passes + the answer against the model's context."""
        from edgevr.sequence import check_context

        text = self.engine.text
        cap = self.max_prompt_tokens or text.max_positions
        n = len(text.encode_user_text(job.prompt))
        if cap is not None and n > cap:
            raise EdgevrError(f"the prompt is {n} tokens, more than the limit of {cap}"
                              + (" (--max-prompt-tokens)" if self.max_prompt_tokens else " (the model's context)"))
        size = job.image.size
        if size not in self._n_tokens:
            self._n_tokens[size] = self.engine.preprocess(job.image).n_tokens
        plan = self.engine.plan([SimpleNamespace(n_tokens=self._n_tokens[size])], job.prompt, mode=job.mode)
        check_context(plan, job.max_new_tokens, text.max_positions, pass2=job.mode != "baseline")
        return len(plan.pass1_ids)

    def _execute(self, batch: list[Job]) -> None:
        t0 = time.perf_counter()
        live = []
        for j in batch:  # each was tokenized and checked when it was submitted
            j.t_start = t0
            live.append(j)
        try:
            results = self._call_engine(live)
        except Exception as e:  # noqa: BLE001
            if len(live) > 1 and isinstance(e, EdgevrError):  # find which request was bad: one by one
                for j in live:
                    self._execute_one(j)
                return
            for j in live:
                self.stats["errors"] += 1
                j.future.set_exception(e)
            return
        self._finish(live, results, time.perf_counter() - t0)

    def _execute_one(self, j: Job) -> None:
        t0 = time.perf_counter()
        try:
            results = self._call_engine([j])
        except Exception as e:  # noqa: BLE001
            self.stats["errors"] += 1
            j.future.set_exception(e)
            return
        self._finish([j], results, time.perf_counter() - t0)

    def _call_engine(self, jobs: list[Job]):
        kw = {}
        for j in jobs:
            j.tokens = []
            j.stream = self.engine.text.decode_stream() if j.on_text is not None else None
        if any(j.on_text is not None for j in jobs):
            kw["on_token"] = lambda i, tok, jobs=jobs: jobs[i]._on_token(tok)
        kw["should_stop"] = lambda jobs=jobs: all(j.stopped() for j in jobs)
        j0 = jobs[0]
        with self._engine_lock:
            if len(jobs) == 1:
                return [self.engine.answer_request(j0.image, j0.request, **kw)]
            self.stats["batches"] += 1
            self.stats["batched_requests"] += len(jobs)
            return self.engine.answer_batch([j.image for j in jobs], [j.prompt for j in jobs], mode=j0.mode, tau=j0.tau,
                                            max_new_tokens=j0.max_new_tokens,
                                            constraint=[j.request.constraint for j in jobs], **kw)

    def _finish(self, jobs: list[Job], results, engine_s: float) -> None:
        now = time.perf_counter()
        self._latency_ewma = engine_s if self._latency_ewma is None else 0.8 * self._latency_ewma + 0.2 * engine_s
        for j, r in zip(jobs, results):
            if j.cancelled.is_set():
                self.stats["cancelled"] += 1
                j.future.set_exception(Cancelled("the request was cancelled"))
                continue
            if j.expired() and (not r.tokens or (r.tokens[-1] not in self.eos
                                                 and len(r.tokens) < j.max_new_tokens)):
                self.stats["errors"] += 1
                j.future.set_exception(RequestTimeout("the request timed out; its generation was stopped"))
                continue
            j._finish_text(r.answer)
            if r.tokens and r.tokens[-1] in self.eos:
                reason = "stop"
            elif len(r.tokens) >= j.max_new_tokens:
                reason = "length"
            else:
                reason = "cancelled"
            timings = {k: round(v, 3) for k, v in r.timings_ms.items()}
            timings["queue"] = round((j.t_start - j.t_submit) * 1e3, 3)
            timings["total"] = round((now - j.t_submit) * 1e3, 3)
            self.stats["requests"] += 1
            self.stats["tokens"] += len(r.tokens)
            self.stats["cache_hits"] += int(bool(getattr(r, "cache_hit", False)))
            j.future.set_result(Answer(r.answer, list(r.tokens), r.mode, bool(r.skipped_pass2), r.first_token_prob,
                                       bool(getattr(r, "cache_hit", False)), timings, j.prompt_tokens, reason,
                                       batch_size=len(jobs), result=r))


def _frame_cache(cache_mb: float):
    if cache_mb < 0:
        raise EdgevrError(f"--cache-mb must be >= 0, got {cache_mb:g}")
    from edgevr.framecache import FrameCache

    return FrameCache.from_mb(cache_mb)
