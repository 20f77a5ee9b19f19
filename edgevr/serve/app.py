"""The FastAPI app over one Session per served model (a reasoner; the request's `model` picks it):
/v1/chat/completions (plain and SSE), /v1/frames (upload once, refer to it by id), /v1/stream (a WebSocket of
camera frames and questions, edgevr.serve.stream), /v1/models, /health, /metrics."""

from __future__ import annotations

import asyncio
import hmac
import json
import logging
import socket
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import Callable

from fastapi import FastAPI, Request, WebSocket
from fastapi.responses import JSONResponse, Response, StreamingResponse
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException

from edgevr.errors import EdgevrError
from edgevr.serve.frames import FrameStore, parse_upload
from edgevr.serve.protocol import ApiError, Limits, check_image, parse_chat
from edgevr.serve.stream import StreamContext, StreamMetrics, serve_stream, threadsafe_queue
from edgevr.session import Cancelled, QueueFull, RequestTimeout, Session, SessionClosed

log = logging.getLogger("edgevr.serve")
STAGE_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)


@dataclass
class ServeConfig:
    limits: Limits = field(default_factory=Limits)
    api_key: str | None = None
    request_timeout: float | None = 120.0
    frames_mb: float = 64.0  # the uploaded-frame store (POST /v1/frames); 0 disables it


class Metrics:
    def __init__(self, state: "State"):
        self.registry = r = CollectorRegistry()
        self.requests = Counter("edgevr_requests", "Chat completion requests by HTTP status", ["status"], registry=r)
        self.latency = Histogram("edgevr_stage_seconds", "Latency per stage (total = submit to answer; queue = "
                                 "waiting for the engine; the rest are the engine's stages)", ["stage"],
                                 buckets=STAGE_BUCKETS, registry=r)
        self.batch = Histogram("edgevr_batch_size", "Requests per engine call", buckets=(1, 2, 3, 4, 6, 8, 16, 32),
                               registry=r)
        self.prompt_tokens = Counter("edgevr_prompt_tokens", "Prompt tokens (pass 1, image span included)", registry=r)
        self.completion_tokens = Counter("edgevr_completion_tokens", "Generated tokens", registry=r)
        self.cache_hits = Counter("edgevr_frame_cache_hits", "Answers served with the frame cache", registry=r)
        self.cache_misses = Counter("edgevr_frame_cache_misses", "Answers computed without the frame cache",
                                    registry=r)
        self.disconnects = Counter("edgevr_client_disconnects", "Requests cancelled by a client disconnect",
                                   registry=r)
        Gauge("edgevr_queue_depth", "Requests waiting for the engine", registry=r).set_function(
            lambda: sum(s.queue_depth() for s in state.sessions.values()))
        Gauge("edgevr_in_flight", "Requests waiting or running", registry=r).set_function(
            lambda: sum(s.in_flight() for s in state.sessions.values()))
        Gauge("edgevr_frame_cache_bytes", "Bytes held by the frame cache", registry=r).set_function(
            lambda: sum(c.bytes for c in state.caches()))
        self.stream = StreamMetrics(r)
        if state.frames is not None:
            r.register(StoreCollector(state.frames))
        Gauge("edgevr_ready", "1 once the model is loaded and warm", registry=r).set_function(
            lambda: float(state.ready))

    def observe(self, ans) -> None:
        for stage, ms in ans.timings_ms.items():
            self.latency.labels(stage).observe(ms / 1e3)
        self.batch.observe(ans.batch_size)
        self.prompt_tokens.inc(ans.prompt_tokens)
        self.completion_tokens.inc(ans.completion_tokens)
        (self.cache_hits if ans.cache_hit else self.cache_misses).inc()


class StoreCollector:
    """The uploaded-frame store's own counts, read at each scrape."""

    def __init__(self, store: FrameStore):
        self.store = store

    def collect(self):
        st = self.store.cache.stats()
        for name in ("hits", "misses", "evictions"):
            yield CounterMetricFamily(f"edgevr_frames_{name}", f"Uploaded-frame look-ups and evictions: {name}",
                                      value=st[name])
        yield GaugeMetricFamily("edgevr_frames_bytes", "Bytes of decoded frames in the store", value=st["bytes"])
        yield GaugeMetricFamily("edgevr_frames_stored", "Frames in the store", value=st["entries"])


class State:
    def __init__(self, frames: FrameStore | None):
        self.sessions: dict[str, Session] = {}  # served model id -> its Session; the first is the default
        self.ready = False
        self.error: str | None = None
        self.frames = frames

    @property
    def session(self) -> Session | None:
        return next(iter(self.sessions.values()), None)

    def serve(self, sessions) -> None:
        self.sessions = named(sessions)
        self.ready = all(s.ready for s in self.sessions.values())

    def caches(self) -> list:
        """Each distinct frame cache once (sessions over one backbone share theirs)."""
        return list({id(s.frame_cache): s.frame_cache for s in self.sessions.values()
                     if s.frame_cache is not None}.values())


def named(sessions) -> dict:
    """A Session, or a dict of served model id -> Session."""
    return dict(sessions) if isinstance(sessions, dict) else {sessions.model_id: sessions}


def error_response(e: ApiError) -> JSONResponse:
    return JSONResponse(e.body(), status_code=e.status, headers=e.headers)


def _api_error(e: BaseException) -> ApiError:
    if isinstance(e, ApiError):
        return e
    if isinstance(e, QueueFull):
        return ApiError(429, str(e), "rate_limit_error", None, "queue_full", {"Retry-After": str(e.retry_after)})
    if isinstance(e, RequestTimeout):
        return ApiError(504, str(e), "timeout_error", None, "request_timeout")
    if isinstance(e, SessionClosed):
        return ApiError(503, str(e), "server_error", None, "shutting_down")
    if isinstance(e, Cancelled):
        return ApiError(499, str(e), "invalid_request_error", None, "cancelled")
    if isinstance(e, EdgevrError):
        return ApiError(400, str(e), "invalid_request_error")
    msg = " ".join(str(e).split())[:300]
    return ApiError(500, f"internal error: {type(e).__name__}: {msg}", "server_error")


def _ext(ans) -> dict:
    return dict(mode=ans.mode, skipped_pass2=ans.skipped_pass2, first_token_prob=ans.first_token_prob,
                timings_ms=ans.timings_ms, cache_hit=ans.cache_hit, batch_size=ans.batch_size, tokens=ans.tokens)


def _usage(ans) -> dict:
    return dict(prompt_tokens=ans.prompt_tokens, completion_tokens=ans.completion_tokens,
                total_tokens=ans.prompt_tokens + ans.completion_tokens)


def _model_card(name: str, s: Session) -> dict:
    fc, d = s.frame_cache, s.engine.describe()
    return {"id": name, "object": "model", "created": int(time.time()), "owned_by": "edgevr", "edgevr": {
        "backend": s.backend, "decoding": "greedy", "reasoner": d.get("reasoner"),
        "frame_cache_mb": fc.max_bytes / 2**20 if fc is not None else 0, "notes": d.get("notes", [])}}


def _finish_reason(ans) -> str:
    return ans.finish_reason if ans.finish_reason in ("stop", "length") else "stop"


def build_app(cfg: ServeConfig, session: "Session | dict | None" = None,
              loader: "Callable[[], Session | dict] | None" = None,
              on_load_error: Callable[[str], None] | None = None) -> FastAPI:
    """`session`: an already loaded one, or a dict of served model id -> Session (the first is the default; kept
    open: the caller closes them), or `loader`, called in a thread at startup and returning either (the app is
    reachable while it runs; /health says 503 until every model is loaded and warm)."""
    state = State(FrameStore(int(cfg.frames_mb * 2**20)) if cfg.frames_mb > 0 else None)
    metrics = Metrics(state)
    limits = cfg.limits

    async def lifespan(app):
        if session is not None:
            state.serve(session)
        else:
            def load():
                try:
                    got = named(loader())
                    limits.modes = next(iter(got.values())).modes
                    state.serve(got)
                    log.info("edgevr serve: %s loaded and warm", ", ".join(got))
                except Exception as e:  # noqa: BLE001 - one line, never a traceback
                    state.error = " ".join(str(e).split()) or type(e).__name__
                    if on_load_error is not None:
                        on_load_error(state.error)
                    else:
                        log.error("edgevr serve: error: %s", state.error)

            threading.Thread(target=load, name="edgevr-load", daemon=True).start()
        yield
        if session is None:  # drain what is queued, then stop the workers
            for s in state.sessions.values():
                await run_in_threadpool(s.close, True)

    app = FastAPI(title="edgevr", lifespan=lifespan, docs_url=None, redoc_url=None, openapi_url=None)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException):  # unknown routes, wrong methods
        kind = "invalid_request_error" if exc.status_code < 500 else "server_error"
        return error_response(ApiError(exc.status_code, str(exc.detail), kind, None, None,
                                       dict(exc.headers or {})))

    app.state.edgevr = state
    app.state.metrics = metrics
    if session is not None:
        limits.modes = state.session.modes if state.sessions else next(iter(named(session).values())).modes

    def authorize(request) -> None:  # an HTTP request or a WebSocket
        if cfg.api_key is None:
            return
        got = request.headers.get("authorization", "")
        if not hmac.compare_digest(got.encode(), f"Bearer {cfg.api_key}".encode()):
            raise ApiError(401, "missing or wrong API key: send 'Authorization: Bearer KEY'", "authentication_error",
                           None, "invalid_api_key", {"WWW-Authenticate": "Bearer"})

    def ready_session(model: str | None = None) -> Session:
        """The session serving `model` (None: the default one)."""
        if state.error is not None:
            raise ApiError(503, f"the model failed to load: {state.error}", "server_error", None, "load_failed")
        if not state.ready or state.session is None:
            raise ApiError(503, "the model is still loading", "server_error", None, "loading", {"Retry-After": "1"})
        if model is None:
            return state.session
        if model not in state.sessions:
            raise ApiError(404, f"the model {model!r} does not exist: this server serves "
                           f"{', '.join(repr(m) for m in state.sessions)}", "invalid_request_error", "model",
                           "model_not_found")
        return state.sessions[model]

    def frame_store() -> FrameStore:
        if state.frames is None:
            raise ApiError(404, "this server keeps no frames (--frames-mb 0): send the image in the request",
                           "invalid_request_error", None, "frames_disabled")
        return state.frames

    async def read_body(request: Request) -> bytes:
        cap = limits.max_image_bytes * 4 // 3 + 2**20  # a base64 image of the largest size plus the JSON around it
        n = request.headers.get("content-length")
        if n is not None and n.isdigit() and int(n) > cap:
            raise ApiError(413, f"the request body is larger than {cap} bytes (--max-image-bytes "
                           f"{limits.max_image_bytes})", "invalid_request_error", None, "request_too_large")
        chunks, size = [], 0
        async for c in request.stream():
            size += len(c)
            if size > cap:
                raise ApiError(413, f"the request body is larger than {cap} bytes", "invalid_request_error", None,
                               "request_too_large")
            chunks.append(c)
        return b"".join(chunks)

    def done(status: int, t0: float, note: str = "") -> None:
        metrics.requests.labels(str(status)).inc()
        log.info("edgevr serve: POST /v1/chat/completions %d %.1f ms%s", status, (time.perf_counter() - t0) * 1e3,
                 f" {note}" if note else "")

    @app.get("/health")
    async def health():
        if state.error is not None:
            e = ApiError(503, f"the model failed to load: {state.error}", "server_error", None, "load_failed")
            return JSONResponse({"status": "error", **e.body()}, status_code=503)
        if not state.ready:
            e = ApiError(503, "the model is still loading", "server_error", None, "loading")
            return JSONResponse({"status": "loading", **e.body()}, status_code=503)
        fc = state.session.frame_cache
        return {"status": "ok", "model": state.session.model_id, "models": list(state.sessions),
                "backend": state.session.backend, "frame_cache": fc.stats() if fc is not None else None,
                "frames": state.frames.cache.stats() if state.frames is not None else None}

    @app.get("/metrics")
    async def prom():
        return Response(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)

    @app.get("/v1/models")
    async def models(request: Request):
        try:
            authorize(request)
            ready_session()
        except ApiError as e:
            return error_response(e)
        return {"object": "list", "data": [_model_card(name, s) for name, s in state.sessions.items()]}

    @app.post("/v1/frames")
    async def upload_frame(request: Request):
        try:
            authorize(request)
            store = frame_store()
            raw = await read_body(request)
            data, fid, ts = parse_upload(raw, request.headers.get("content-type", ""), dict(request.query_params),
                                         limits)
            frame = await run_in_threadpool(store.add, data, fid, ts)
        except Exception as e:  # noqa: BLE001
            return error_response(_api_error(e))
        return frame.describe()

    @app.get("/v1/frames/{frame_id}")
    async def get_frame(request: Request, frame_id: str):
        try:
            authorize(request)
            return frame_store().get(frame_id).describe()
        except ApiError as e:
            return error_response(e)

    @app.delete("/v1/frames/{frame_id}")
    async def delete_frame(request: Request, frame_id: str):
        try:
            authorize(request)
            frame_store().delete(frame_id)
        except ApiError as e:
            return error_response(e)
        return {"id": frame_id, "object": "frame", "deleted": True}

    stream_ctx = StreamContext(limits, cfg.request_timeout, metrics.stream, authorize, ready_session,
                               lambda: list(state.sessions), lambda fid: frame_store().get(fid), _api_error)

    @app.websocket("/v1/stream")
    async def stream(ws: WebSocket):
        await serve_stream(ws, stream_ctx)

    @app.post("/v1/chat/completions")
    async def chat(request: Request):
        t0 = time.perf_counter()
        try:
            authorize(request)
            ready_session()
            raw = await read_body(request)
            req = await run_in_threadpool(parse_chat, raw, limits)
            s = ready_session(req.model)
            if req.frame_id is not None:
                image = frame_store().get(req.frame_id).image
            else:
                image = await run_in_threadpool(check_image, req.image_bytes)
            queue, put = threadsafe_queue()
            job = await run_in_threadpool(  # tokenized and checked in the request's own thread, never the engine's
                s.submit, image, req.request,
                on_text=put if req.stream else None, timeout=cfg.request_timeout)
        except Exception as e:  # noqa: BLE001 - every failure is an OpenAI error object
            err = _api_error(e)
            done(err.status, t0, err.message if err.status >= 500 or err.status == 429 else "")
            return error_response(err)
        cid, created = f"chatcmpl-{uuid.uuid4().hex}", int(time.time())
        fut = asyncio.wrap_future(job.future)
        if not req.stream:
            return await _plain(request, s, job, fut, cid, created, t0)
        job.future.add_done_callback(lambda f: put(None))
        return StreamingResponse(_sse(s, job, queue, cid, created, req.include_usage, t0),
                                 media_type="text/event-stream", headers={"Cache-Control": "no-cache"})

    async def _plain(request, s, job, fut, cid, created, t0):
        async def watch():  # the body is read: the next message is the client going away
            while True:
                msg = await request.receive()
                if msg["type"] == "http.disconnect":
                    job.cancel()
                    return

        watcher = asyncio.ensure_future(watch())
        try:
            ans = await fut
        except Exception as e:  # noqa: BLE001
            err = _api_error(e)
            if err.status == 499:
                metrics.disconnects.inc()
            done(err.status, t0, err.message if err.status >= 500 else "")
            return error_response(err)
        finally:
            watcher.cancel()
        metrics.observe(ans)
        done(200, t0)
        return {"id": cid, "object": "chat.completion", "created": created, "model": s.model_id,
                "choices": [{"index": 0, "message": {"role": "assistant", "content": ans.answer},
                             "finish_reason": _finish_reason(ans), "logprobs": None}],
                "usage": _usage(ans), "edgevr": _ext(ans)}

    async def _sse(s, job, queue, cid, created, include_usage, t0):
        def chunk(delta, finish=None, **extra):
            return "data: " + json.dumps({"id": cid, "object": "chat.completion.chunk", "created": created,
                                          "model": s.model_id, "choices": [{"index": 0, "delta": delta,
                                                                            "finish_reason": finish}],
                                          **extra}) + "\n\n"

        status = 200
        try:
            yield chunk({"role": "assistant", "content": ""})
            while True:
                x = await queue.get()
                if x is None:
                    break
                yield chunk({"content": x})
            try:
                ans = job.future.result()
            except Exception as e:  # noqa: BLE001 - the stream has started: the error goes in it
                err = _api_error(e)
                status = err.status
                yield "data: " + json.dumps(err.body()) + "\n\n"
                yield "data: [DONE]\n\n"
                return
            metrics.observe(ans)
            yield chunk({}, _finish_reason(ans), edgevr=_ext(ans))
            if include_usage:
                yield "data: " + json.dumps({"id": cid, "object": "chat.completion.chunk", "created": created,
                                             "model": s.model_id, "choices": [], "usage": _usage(ans)}) + "\n\n"
            yield "data: [DONE]\n\n"
        except BaseException:  # the client went away (the response task is cancelled)
            status = 499
            raise
        finally:
            if not job.future.done():
                job.cancel()
            if status == 499:
                metrics.disconnects.inc()
            done(status, t0, "client disconnected" if status == 499 else "")

    return app


class ServerThread:
    """uvicorn on 127.0.0.1 (a free port by default) in a background thread: for tests and benchmarks.
    `with ServerThread(app) as srv: ... srv.url`."""

    def __init__(self, app, host: str = "127.0.0.1", port: int = 0, log_level: str = "warning"):
        import uvicorn

        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((host, port))
        self.host, self.port = host, self.sock.getsockname()[1]
        self.url = f"http://{host}:{self.port}"
        config = uvicorn.Config(app, log_level=log_level, access_log=False, lifespan="on",
                                timeout_graceful_shutdown=30)
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]}, daemon=True,
                                       name="edgevr-uvicorn")

    def start(self, ready_timeout: float = 60.0) -> "ServerThread":
        self.thread.start()
        t = time.monotonic()
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() - t > ready_timeout:
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.01)
        return self

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(30)
        self.sock.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()
