"""`edgevr serve`: an OpenAI-compatible HTTP endpoint over one in-process Session (FastAPI + uvicorn).

    edgevr serve --model small-qwen2.5-vl --port 8000
    edgevr serve --backend onnx --artifact art/ --max-batch 1 --api-key "$KEY" --cache-mb 256
    edgevr serve --model mini-social --reasoner shipped=auto --reasoner mine=ckpt/reasoner   # "model" picks one

Binds 127.0.0.1 unless --host says otherwise. The port is open while the model loads (GET /health is 503
until it is loaded and warm). SIGTERM (or Ctrl-C) stops taking connections, answers the requests already in
flight, then exits 0. Needs the `serve` extra: pip install -e ".[serve]"."""

from __future__ import annotations

import argparse
import logging
import os
import sys
import threading


def add_parser(sub) -> None:
    from edgevr.cliargs import (NONNEG, POSITIVE_INT, TOKENS, UNIT, ModelArgs, Range, add_decode, add_fields,
                                add_max_pixels)
    from edgevr.constants import DEFAULT_CACHE_MB

    p = sub.add_parser("serve", help="an OpenAI-compatible HTTP server (POST /v1/chat/completions)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_fields(p, ModelArgs, exclude=("reasoner",))
    p.add_argument("--reasoner", action="append", default=None, metavar="[NAME=]DIR",
                   help="a trained reasoner directory, random:SEED, init, none or auto (default); repeat it as "
                        "NAME=DIR to serve several reasoners on one backbone, the request's model naming one "
                        "(the first is the default)")
    p.add_argument("--frames-mb", type=NONNEG, default=64.0,
                   help="MiB of decoded frames kept for POST /v1/frames (least recently used out; 0 disables)")
    p.add_argument("--backend", default="torch", choices=["torch", "onnx"])
    p.add_argument("--artifact", default=None, help="artifact directory for --backend onnx")
    p.add_argument("--device", default="cpu", help="cpu or cuda (onnx: auto, cpu or cuda)")
    add_decode(p)
    p.add_argument("--host", default="127.0.0.1", help="interface to bind (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=Range(int, 0, 65535), default=8000, help="port (0: any free port, printed at start)")
    p.add_argument("--max-queue", type=POSITIVE_INT, default=16,
                   help="requests that may wait for the engine; beyond it 429 with Retry-After")
    p.add_argument("--max-batch", type=Range(int, 1, 1024), default=1,
                   help="torch: up to this many waiting requests with the same layout run as one batch")
    p.add_argument("--batch-wait-ms", type=NONNEG, default=5.0,
                   help="how long the first request of a batch waits for others (with --max-batch > 1)")
    p.add_argument("--request-timeout", type=NONNEG, default=120.0,
                   help="seconds; a request past it is stopped and answered 504 (0: no limit)")
    p.add_argument("--max-image-bytes", type=POSITIVE_INT, default=10 * 2**20, help="larger images are answered 413")
    p.add_argument("--max-tokens", type=TOKENS, default=1024, help="the largest max_tokens a request may ask for")
    p.add_argument("--default-max-tokens", type=TOKENS, default=32, help="max_tokens when a request gives none")
    p.add_argument("--max-prompt-bytes", type=POSITIVE_INT, default=256 * 1024,
                   help="a longer question is answered 400 before it is queued")
    p.add_argument("--max-prompt-tokens", type=POSITIVE_INT, default=None,
                   help="a question with more tokens is answered 400 before it is queued (default: the context)")
    p.add_argument("--default-mode", default="loop", choices=["baseline", "naive", "loop", "adaptive"])
    p.add_argument("--tau", type=UNIT, default=0.9, help="default tau for mode adaptive")
    p.add_argument("--api-key", default=os.environ.get("EDGEVR_API_KEY"),
                   help="require 'Authorization: Bearer KEY' on /v1/* (default: $EDGEVR_API_KEY, else none)")
    p.add_argument("--image-dir", action="append", default=[],
                   help="allow local image paths under this folder (repeatable); remote URLs are never fetched")
    p.add_argument("--cache-mb", type=NONNEG, default=DEFAULT_CACHE_MB,
                   help=f"frame cache size in MiB (default {DEFAULT_CACHE_MB}; 0 disables)")
    p.add_argument("--threads", type=Range(int, 0, 4096), default=0, help="engine intra-op threads (0: the library default)")
    p.add_argument("--no-warmup", action="store_true", help="skip the warm-up answer at start")
    add_max_pixels(p)
    p.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    p.set_defaults(func=cmd_serve)


def _draining_server_class():
    import contextlib
    import signal

    import uvicorn

    class DrainingServer(uvicorn.Server):
        """uvicorn, except that after a SIGTERM/SIGINT drain the process exits normally (status 0) instead of
        re-raising the signal."""

        @contextlib.contextmanager
        def capture_signals(self):
            sigs = (signal.SIGINT, signal.SIGTERM)
            prev = {s: signal.signal(s, self.handle_exit) for s in sigs}
            try:
                yield
            finally:
                for s, h in prev.items():
                    signal.signal(s, h)

    return DrainingServer


def cmd_serve(args) -> int:
    from edgevr.errors import EdgevrError

    try:
        import fastapi  # noqa: F401
        import prometheus_client  # noqa: F401
        import uvicorn
    except ImportError as e:
        raise EdgevrError(f"edgevr serve needs the serve extra ({e.name} is missing): "
                          "pip install -e \".[serve]\"") from None
    from edgevr.serve.app import ServeConfig, build_app

    _DrainingServer = _draining_server_class()
    from edgevr.serve.protocol import Limits
    from edgevr.session import Session

    if args.backend == "onnx" and not args.artifact:
        raise EdgevrError("--backend onnx needs --artifact DIR (make one with `edgevr export`)")
    from edgevr.datasets import apply_max_pixels

    apply_max_pixels(args)
    for d in args.image_dir:
        if not os.path.isdir(d):
            raise EdgevrError(f"--image-dir {d}: not a directory")
    if args.max_queue < 0 or args.max_batch < 1 or args.batch_wait_ms < 0 or args.max_image_bytes < 1:
        raise EdgevrError("--max-queue must be >= 0, --max-batch >= 1, --batch-wait-ms >= 0, --max-image-bytes >= 1")
    if not 0 <= args.tau <= 1:
        raise EdgevrError(f"--tau must be in [0, 1], got {args.tau:g}")
    logging.basicConfig(level=getattr(logging, args.log_level.upper()), format="%(message)s", stream=sys.stderr)
    limits = Limits(max_image_bytes=args.max_image_bytes, max_tokens=args.max_tokens,
                    default_max_tokens=min(args.default_max_tokens, args.max_tokens), image_dirs=args.image_dir,
                    default_mode=args.default_mode, default_tau=args.tau)
    cfg = ServeConfig(limits=limits, api_key=args.api_key or None, request_timeout=args.request_timeout or None,
                      frames_mb=args.frames_mb)
    reasoners = parse_reasoners(args.reasoner or ["auto"])
    if len(reasoners) > 1 and args.backend != "torch":
        raise EdgevrError("several --reasoner NAME=DIR share one backbone on the torch backend only (an artifact "
                          "holds its own reasoner)")

    def load() -> dict:
        sessions: dict = {}
        try:
            for name, reasoner in reasoners:
                first = next(iter(sessions.values()), None)
                s = _load(reasoner, name, first)
                sessions[s.model_id] = s
            limit = s.engine.text.max_positions
            if limit is not None and args.max_tokens >= limit:
                raise EdgevrError(f"--max-tokens {args.max_tokens} does not fit the model's context of {limit} "
                                  "positions")
        except BaseException:
            for s in sessions.values():
                s.close()
            raise
        return sessions

    lock = threading.Lock()

    def _load(reasoner: str, name: str | None, first) -> Session:
        return Session.load(args.model, reasoner=reasoner, backend=args.backend, artifact=args.artifact,
                            dtype=args.dtype, order=args.order, ablation=args.ablation, quant=args.quant,
                            pass2_layout=args.pass2_layout,
                            seed=args.seed, device=args.device, cache_mb=args.cache_mb, max_batch=args.max_batch,
                            batch_wait_ms=args.batch_wait_ms, max_queue=args.max_queue, warmup=not args.no_warmup,
                            threads=args.threads, max_prompt_bytes=args.max_prompt_bytes,
                            max_prompt_tokens=args.max_prompt_tokens, model_id=name,
                            engine=None if first is None else first.engine, engine_lock=lock, decode=args.decode)

    failed: list[str] = []
    server_box: list = []

    def on_load_error(msg: str) -> None:
        failed.append(msg)
        if server_box:
            server_box[0].should_exit = True

    _check_port(args.host, args.port)
    app = build_app(cfg, loader=load, on_load_error=on_load_error)
    config = uvicorn.Config(app, host=args.host, port=args.port, log_config=None, access_log=False, lifespan="on",
                            log_level=args.log_level, ws_max_size=args.max_image_bytes * 4 // 3 + 2**20, timeout_graceful_shutdown=max(30.0, args.request_timeout or 0))
    server = _DrainingServer(config)
    server_box.append(server)
    server.run()  # SIGTERM/SIGINT: stop accepting, finish in-flight requests, drain the session, return
    if failed:
        print(f"edgevr: error: {failed[0]}", file=sys.stderr)
        return 2
    if not server.started:
        raise EdgevrError(f"could not serve on {args.host}:{args.port} (is the port in use?)")
    return 0


def parse_reasoners(values: list[str]) -> list[tuple[str | None, str]]:
    """--reasoner values -> (served name or None: the model's own, reasoner spec). NAME=DIR names one; a bare DIR
    (or random:SEED, none, ...) is served under the model's name, at most one of them."""
    import re

    from edgevr.errors import EdgevrError

    out = []
    for v in values:
        name, eq, spec = v.partition("=")
        if eq and re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}", name) and spec:
            out.append((name, spec))
        elif eq and not spec:
            raise EdgevrError(f"--reasoner {v}: give NAME=DIR (the reasoner after the '=')")
        else:
            out.append((None, v))
    names = [n for n, _ in out]
    if names.count(None) > 1:
        raise EdgevrError("at most one --reasoner without a NAME= (it is served under the model's name); name the "
                          "others: --reasoner NAME=DIR")
    dup = {n for n in names if n is not None and names.count(n) > 1}
    if dup:
        raise EdgevrError(f"--reasoner names must differ: {', '.join(sorted(dup))} is given twice")
    return out


def _check_port(host: str, port: int) -> None:
    """One line before any loading when the address cannot be bound (uvicorn would exit with its own message)."""
    import socket

    from edgevr.errors import EdgevrError

    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as e:
        raise EdgevrError(f"--host {host}: {e.strerror}") from None
    family, _, _, _, addr = infos[0]
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(addr)
        except OSError as e:
            raise EdgevrError(f"cannot serve on {host}:{port}: {e.strerror} (is the port in use?)") from None
