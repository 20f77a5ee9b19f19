"""/v1/stream: a camera on a WebSocket. The client pushes frames and questions on one socket; the server answers
about "now" and streams the answer back token by token.

Client -> server
  a binary message                    one encoded frame (PNG or JPEG bytes)
  {"type": "frame", "image": "data:image/png;base64,...", "frame_id": "cam0-17", "timestamp": 12.5}
  {"type": "question", "text": "Who wants help?", "id": "q1", "max_tokens": 16, "mode": "loop", "tau": 0.9,
   "model": "NAME", "frame_id": "ID"}  (frame_id: an uploaded frame instead of the stream's newest)
  {"type": "cancel"}                  stop the question being answered
Server -> client
  {"type": "ready", "model": ..., "models": [...]}
  {"type": "token", "question_id", "frame_id", "frame_seq", "text"}         as the answer is decoded
  {"type": "answer", "question_id", "frame_id", "frame_seq", "text", "tokens", "finish_reason", "mode",
   "skipped_pass2", "cache_hit", "timings_ms", "frame_age_ms", "frames": {received, dropped, taken, fresh}}
  {"type": "cancelled", "question_id", "reason": "cancel" | "superseded"}
  {"type": "error", "question_id", "error": {message, type, param, code}}   the socket stays open

Latest frame wins (edgevr.latest, the dora node's slot): frames that arrive while a question is being answered
replace each other and are counted as dropped, never queued; a question is answered about the newest frame at the
moment it goes to the engine (it waits for the first frame). One question at a time per socket: a new question
supersedes the one being answered, which stops at the engine's next boundary (after pass 1, after the re-encode,
each decode step), as a cancel message or a disconnect does. A frame is checked when it arrives (size, PNG/JPEG
header, the image gate's size limits) and decoded only when a question takes it."""

from __future__ import annotations

import asyncio
import io
import json
import time
from dataclasses import dataclass
from typing import Callable

from prometheus_client import Counter, Gauge
from starlette.concurrency import run_in_threadpool
from starlette.websockets import WebSocket, WebSocketDisconnect

from edgevr.errors import EdgevrError
from edgevr.latest import LatestFrame
from edgevr.request import Request
from edgevr.serve.frames import check_timestamp
from edgevr.serve.protocol import ApiError, bad, check_frame_id, check_image, image_bytes, too_large
from edgevr.session import Cancelled


def threadsafe_queue() -> tuple[asyncio.Queue, Callable]:
    """An asyncio queue of this event loop and a put() the engine's thread may call."""
    loop, queue = asyncio.get_running_loop(), asyncio.Queue()

    def put(x) -> None:
        try:
            loop.call_soon_threadsafe(queue.put_nowait, x)
        except RuntimeError:  # the event loop is gone (shutdown)
            pass

    return queue, put


class StreamMetrics:
    def __init__(self, r):
        self.frames = Counter("edgevr_stream_frames", "Frames received on /v1/stream", registry=r)
        self.dropped = Counter("edgevr_stream_frames_dropped", "Stream frames replaced before a question took them",
                               registry=r)
        self.bad_frames = Counter("edgevr_stream_bad_frames", "Stream frames refused on arrival", registry=r)
        self.answers = Counter("edgevr_stream_answers", "Questions answered on /v1/stream", registry=r)
        self.cancelled = Counter("edgevr_stream_cancelled", "Stream questions stopped (cancel, superseded, gone)",
                                 registry=r)
        self.connections = Gauge("edgevr_stream_connections", "Open /v1/stream sockets", registry=r)


def check_frame(data: bytes, limits) -> None:
    """A cheap look at a frame on arrival: its size, a PNG/JPEG header and the image gate's limits; the pixels are
    decoded only when a question takes it."""
    from PIL import Image

    from edgevr.datasets import check_size

    if len(data) > limits.max_image_bytes:
        raise too_large(limits, "image")
    try:
        with Image.open(io.BytesIO(data)) as im:
            fmt, (w, h) = im.format, im.size
    except Exception:  # noqa: BLE001 - PIL raises many kinds on junk
        raise bad("the frame is not a PNG or JPEG image", "image", "invalid_image") from None
    if fmt not in ("PNG", "JPEG"):
        raise bad(f"unsupported frame format {fmt}: send PNG or JPEG", "image", "invalid_image_format")
    try:
        check_size(w, h, "frame")
    except EdgevrError as e:
        raise bad(str(e), "image", "invalid_image") from None


def parse_question(msg: dict, limits) -> tuple[Request, str | None, str | None, str | None]:
    """(Request, client question id, model, frame_id) of a question message; 400 for anything else."""
    unknown = set(msg) - {"type", "text", "id", "max_tokens", "mode", "tau", "model", "frame_id"}
    if unknown:
        raise bad(f"unknown question field(s): {', '.join(sorted(unknown))}")
    text, qid, model = msg.get("text"), msg.get("id"), msg.get("model")
    if not isinstance(text, str) or not text.strip():
        raise bad("a question needs a non-empty 'text'", "text", "empty_prompt")
    if qid is not None and (not isinstance(qid, str) or len(qid) > 128):
        raise bad("'id' must be a string of at most 128 characters", "id")
    if model is not None and not isinstance(model, str):
        raise bad("'model' must be a string", "model")
    n = msg.get("max_tokens", limits.default_max_tokens)
    if not isinstance(n, int) or isinstance(n, bool) or not 1 <= n <= limits.max_tokens:
        raise bad(f"'max_tokens' must be an integer between 1 and {limits.max_tokens}", "max_tokens")
    mode = msg.get("mode", limits.default_mode)
    if mode not in limits.modes:
        raise bad(f"unknown mode {mode!r}; use one of {', '.join(limits.modes)}", "mode", "invalid_mode")
    fid = msg.get("frame_id")
    try:
        req = Request(text, mode, msg.get("tau", limits.default_tau), n)
    except EdgevrError as e:
        raise bad(str(e), "tau" if str(e).startswith("tau") else "text") from None
    return req, qid, model, None if fid is None else check_frame_id(fid)


def parse_frame(msg: dict, limits) -> tuple[bytes, dict]:
    unknown = set(msg) - {"type", "image", "frame_id", "timestamp"}
    if unknown:
        raise bad(f"unknown frame field(s): {', '.join(sorted(unknown))}")
    url = msg.get("image")
    if not isinstance(url, str) or not url.startswith("data:"):
        raise bad("a frame message needs 'image': a data:image/png;base64,... URL (or send the bytes as a binary "
                  "message)", "image", "missing_image")
    data, _ = image_bytes(url, limits, "image")
    meta = {}
    if msg.get("frame_id") is not None:
        meta["frame_id"] = check_frame_id(msg["frame_id"])
    if msg.get("timestamp") is not None:
        meta["timestamp"] = check_timestamp(msg["timestamp"])  # finite: it is echoed back in JSON
    return data, meta


@dataclass
class StreamContext:
    """What the endpoint needs from the app."""

    limits: object  # edgevr.serve.protocol.Limits
    request_timeout: float | None
    metrics: StreamMetrics
    authorize: Callable  # (connection) -> None or ApiError
    session: Callable  # (model or None) -> Session or ApiError
    models: Callable  # () -> the served model ids
    frame: Callable  # (frame_id) -> StoredFrame or ApiError
    api_error: Callable  # (exception) -> ApiError


class Conn:
    """One socket's state: the newest frame, the question being answered and the one waiting."""

    def __init__(self, ws: WebSocket, ctx: StreamContext):
        self.ws, self.ctx, self.metrics = ws, ctx, ctx.metrics
        self.latest = LatestFrame()
        self.pending = None  # (Request, question id, model, frame_id) waiting to start
        self.running = None  # [job, question id, why] of the question being answered
        self.wake = asyncio.Event()
        self.send_lock = asyncio.Lock()
        self.questions = 0
        self.closed = False

    async def send(self, msg: dict) -> None:
        if self.closed:
            return
        async with self.send_lock:
            try:
                await self.ws.send_text(json.dumps(msg))
            except Exception:  # noqa: BLE001 - the client is gone: the receive loop sees it and cleans up
                self.closed = True

    def error(self, e: BaseException, question_id=None) -> dict:
        return {"type": "error", "question_id": question_id, **self.ctx.api_error(e).body()}

    def stop_running(self, why: str) -> None:
        if self.running is not None:
            self.running[2] = why
            if self.running[0] is not None:
                self.running[0].cancel()

    async def on_message(self, msg) -> None:
        limits = self.ctx.limits
        if msg.get("bytes") is not None:
            self.add_frame(msg["bytes"], {})
            return
        try:
            body = json.loads(msg.get("text") or "")
        except (json.JSONDecodeError, RecursionError):
            raise bad("a text message must be a JSON object with a 'type' (frame, question or cancel)") from None
        kind = body.get("type") if isinstance(body, dict) else None
        if kind == "frame":
            self.add_frame(*parse_frame(body, limits))
        elif kind == "question":
            q = parse_question(body, limits)
            self.questions += 1
            if self.pending is not None:
                await self.send({"type": "cancelled", "question_id": self.pending[1], "reason": "superseded"})
                self.metrics.cancelled.inc()
            self.pending = q
            self.stop_running("superseded")
            self.wake.set()
        elif kind == "cancel":
            if self.pending is not None:
                await self.send({"type": "cancelled", "question_id": self.pending[1], "reason": "cancel"})
                self.metrics.cancelled.inc()
                self.pending = None
            self.stop_running("cancel")
        else:
            raise bad(f"unknown message type {kind!r}: use frame, question or cancel", "type")

    def add_frame(self, data: bytes, meta: dict) -> None:
        try:
            check_frame(data, self.ctx.limits)
        except ApiError:
            self.metrics.bad_frames.inc()
            raise
        dropped = self.latest.dropped
        self.latest.put(data, meta)
        self.metrics.frames.inc()
        self.metrics.dropped.inc(self.latest.dropped - dropped)
        self.wake.set()

    async def answer_loop(self) -> None:
        while not self.closed:
            await self.wake.wait()
            self.wake.clear()
            if self.pending is None or (self.pending[3] is None and self.latest.newest is None):
                continue  # no question, or a question waiting for the first frame
            q, self.pending = self.pending, None
            await self.answer(*q)

    async def answer(self, req: Request, qid, model, frame_id) -> None:
        tokens, put = threadsafe_queue()
        self.running = [None, qid, None]
        try:
            s = self.ctx.session(model)
            if frame_id is not None:
                fid, seq, t_in, ts = frame_id, None, None, None
                image = self.ctx.frame(frame_id).image
            else:
                frame = self.latest.take()
                fid, seq, t_in = frame.meta.get("frame_id", f"seq-{frame.seq}"), frame.seq, frame.received
                ts = frame.meta.get("timestamp")
                image = await run_in_threadpool(check_image, frame.value)
            t_start = time.perf_counter()
            job = await run_in_threadpool(s.submit, image, req, on_text=put, timeout=self.ctx.request_timeout)
            self.running[0] = job
            if self.running[2] is not None:  # superseded or cancelled while it was being submitted
                job.cancel()
            job.future.add_done_callback(lambda f: put(None))
            where = {"question_id": qid, "frame_id": fid, "frame_seq": seq}
            while (x := await tokens.get()) is not None:
                await self.send({"type": "token", **where, "text": x})
            ans = await asyncio.wrap_future(job.future)
        except Exception as e:  # noqa: BLE001 - every failure is one message; the socket stays open
            why = self.running[2]
            if why is not None and isinstance(e, Cancelled):
                self.metrics.cancelled.inc()
                await self.send({"type": "cancelled", "question_id": qid, "reason": why})
            else:
                await self.send(self.error(e, qid))
            return
        finally:
            self.running = None
        self.metrics.answers.inc()
        await self.send({"type": "answer", **where, "text": ans.answer, "tokens": ans.tokens,
                         "finish_reason": ans.finish_reason, "mode": ans.mode, "skipped_pass2": ans.skipped_pass2,
                         "cache_hit": ans.cache_hit, "timings_ms": ans.timings_ms,
                         "timestamp": ts, "frame_age_ms": None if t_in is None else round((t_start - t_in) * 1e3, 3),
                         "frames": self.latest.stats()})


async def serve_stream(ws: WebSocket, ctx: StreamContext) -> None:
    await ws.accept()
    try:
        ctx.authorize(ws)
        s = ctx.session(None)
    except ApiError as e:
        await ws.send_text(json.dumps({"type": "error", "question_id": None, **e.body()}))
        await ws.close(code=1008 if e.status == 401 else 1013)
        return
    metrics = ctx.metrics
    conn = Conn(ws, ctx)
    metrics.connections.inc()
    await conn.send({"type": "ready", "model": s.model_id, "models": ctx.models()})
    worker = asyncio.ensure_future(conn.answer_loop())
    try:
        while True:
            msg = await ws.receive()
            if msg["type"] == "websocket.disconnect":
                break
            try:
                await conn.on_message(msg)
            except Exception as e:  # noqa: BLE001 - a bad message is answered, never the end of the socket
                await conn.send(conn.error(e))
    except WebSocketDisconnect:
        pass
    finally:
        conn.closed = True
        conn.pending = None
        conn.stop_running("gone")
        conn.wake.set()
        worker.cancel()
        metrics.connections.dec()
