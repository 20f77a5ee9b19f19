"""`edgevr bench-serve`: drive a running `edgevr serve` with the official openai client and report its latency in
the field's terms (the metric names of vLLM's `bench serve`).

    edgevr serve --model tiny-qwen2.5-vl --cache-mb 64 --port 8000 &
    edgevr bench-serve --url http://127.0.0.1:8000 --concurrency 1,2,4 --num-prompts 24 --synthetic 6 \\
        --questions-per-frame 4 --max-tokens 16 --slo-ttft-ms 500 --slo-e2el-ms 3000 \\
        --out benchmarks/results/bench_serve.json --plot benchmarks/results/bench_serve.png

Workload: frames from --frames DIR (PNG/JPEG) or --synthetic N rendered scenes (edgevr.synth), each asked
--questions-per-frame questions in turn; every frame is uploaded once (POST /v1/frames) and named by id, unless
--no-upload sends the bytes with each request. Load: a --concurrency sweep (C clients, each sending its next
request when the last is answered) or a --request-rate sweep (Poisson arrivals at R requests/s; inf: all at once).
Every request streams. Per request: TTFT (send -> first text), ITL (between text chunks), TPOT ((E2E - TTFT) /
(output tokens - 1)), E2E latency; per level: mean / median / p90 / p99 of each, requests/s, output tokens/s,
goodput (requests/s meeting every SLO given), the frame-cache hit rate. Writes one JSON with the machine."""

from __future__ import annotations

import argparse
import base64
import io
import json
import math
import os
import random
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

QUESTIONS = ["Who is waiting for the robot?", "Is it safe to pass between the two people?",
             "Which way should the robot turn?", "Is anyone upset?", "What is the person on the left doing?",
             "How many people are there?"]
PERCENTILES = (50, 90, 99)


@dataclass
class Outcome:
    """One request as the client saw it (seconds on its perf_counter clock; None where it failed)."""

    ok: bool
    e2el: float = 0.0
    ttft: float | None = None
    itl: list = field(default_factory=list)
    output_tokens: int = 0
    prompt_tokens: int = 0
    cache_hit: bool | None = None
    error: str | None = None


def percentile(xs: list, q: float) -> float:
    """Linear interpolation between closest ranks (numpy's default)."""
    xs = sorted(xs)
    if not xs:
        return float("nan")
    k = (len(xs) - 1) * q / 100
    lo, hi = math.floor(k), math.ceil(k)
    return xs[lo] + (xs[hi] - xs[lo]) * (k - lo)


def stat_block(name: str, xs_s: list) -> dict:
    ms = [x * 1e3 for x in xs_s]
    n = len(ms)
    mean = sum(ms) / n if n else float("nan")
    std = math.sqrt(sum((x - mean) ** 2 for x in ms) / n) if n else float("nan")
    out = {f"mean_{name}_ms": mean, f"median_{name}_ms": percentile(ms, 50), f"std_{name}_ms": std}
    out.update({f"p{q}_{name}_ms": percentile(ms, q) for q in PERCENTILES if q != 50})
    return {k: round(v, 3) if math.isfinite(v) else None for k, v in out.items()}


def tpot(o: Outcome) -> float | None:
    return (o.e2el - o.ttft) / (o.output_tokens - 1) if o.ttft is not None and o.output_tokens > 1 else None


def summarize(outs: list[Outcome], duration: float, slo: dict) -> dict:
    """vLLM bench serve's names (plus p90); goodput counts the requests that met every SLO given (ms)."""
    ok = [o for o in outs if o.ok]
    tpots = [t for t in map(tpot, ok) if t is not None]

    def good(o: Outcome) -> bool:
        got = dict(ttft=o.ttft, tpot=tpot(o), e2el=o.e2el)
        return all(got[k] is None or got[k] * 1e3 <= v for k, v in slo.items())

    hits = [o.cache_hit for o in ok if o.cache_hit is not None]
    out = dict(completed=len(ok), failed=len(outs) - len(ok), duration=round(duration, 3),
               total_input_tokens=sum(o.prompt_tokens for o in ok),
               total_output_tokens=sum(o.output_tokens for o in ok),
               request_throughput=round(len(ok) / duration, 4) if duration else None,
               output_throughput=round(sum(o.output_tokens for o in ok) / duration, 3) if duration else None,
               request_goodput=round(sum(good(o) for o in ok) / duration, 4) if duration and slo else None,
               cache_hit_rate=round(sum(hits) / len(hits), 4) if hits else None)
    out.update(stat_block("ttft", [o.ttft for o in ok if o.ttft is not None]))
    out.update(stat_block("tpot", tpots))
    out.update(stat_block("itl", [x for o in ok for x in o.itl]))
    out.update(stat_block("e2el", [o.e2el for o in ok]))
    errors = sorted({o.error for o in outs if o.error})
    if errors:
        out["errors"] = errors[:5]
    return out


# --- the workload ------------------------------------------------------------------------------------------------
def load_frames(folder: str | None, synthetic: int, size: tuple[int, int]) -> list[bytes]:
    """PNG/JPEG bytes: every image of `folder` (sorted), or `synthetic` rendered scenes."""
    from edgevr.errors import EdgevrError

    if folder:
        files = sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
        if not files:
            raise EdgevrError(f"--frames {folder}: no .png or .jpg files")
        return [p.read_bytes() for p in files]
    from edgevr.synth import make_sample

    out = []
    for i in range(synthetic):
        buf = io.BytesIO()
        make_sample(i, 0, size).image.save(buf, "PNG")
        out.append(buf.getvalue())
    return out


def image_urls(base: str, frames: list[bytes], upload: bool, headers: dict) -> list[str]:
    """What each request's image_url says: an uploaded frame's edgevr_frame://ID, or the bytes as a data URL."""
    if not upload:
        return ["data:image/png;base64," + base64.b64encode(f).decode() for f in frames]
    httpx = _httpx()
    from edgevr.errors import EdgevrError

    urls = []
    for i, data in enumerate(frames):
        r = httpx.post(base + "/v1/frames", content=data, headers={**headers, "Content-Type": "image/png"},
                       params={"frame_id": f"bench-{i}"}, timeout=60)
        if r.status_code != 200:
            raise EdgevrError(f"POST /v1/frames: {r.status_code} {r.text[:200]}")
        urls.append("edgevr_frame://" + r.json()["id"])
    return urls


def one_request(client, model: str | None, url: str, question: str, max_tokens: int) -> Outcome:
    import openai

    msgs = [{"role": "user", "content": [{"type": "image_url", "image_url": {"url": url}},
                                         {"type": "text", "text": question}]}]
    t0 = time.perf_counter()
    o = Outcome(ok=False)
    last = None
    try:
        stream = client.chat.completions.create(model=model, messages=msgs, max_tokens=max_tokens, stream=True,
                                                stream_options={"include_usage": True})
        for chunk in stream:
            if chunk.usage is not None:
                o.output_tokens, o.prompt_tokens = chunk.usage.completion_tokens, chunk.usage.prompt_tokens
            if not chunk.choices:
                continue
            ext = (chunk.model_extra or {}).get("edgevr")
            if ext is not None:
                o.cache_hit = bool(ext.get("cache_hit"))
            if chunk.choices[0].delta.content:
                now = time.perf_counter()
                if o.ttft is None:
                    o.ttft = now - t0
                else:
                    o.itl.append(now - last)
                last = now
        o.ok = True
    except openai.APIError as e:
        o.error = f"{type(e).__name__}: {' '.join(str(e).split())[:160]}"
    o.e2el = time.perf_counter() - t0
    return o


@dataclass
class Workload:
    base: str
    model: str | None
    api_key: str
    urls: list
    questions_per_frame: int
    num_prompts: int
    max_tokens: int

    def request(self, i: int) -> tuple[str, str]:
        """Request i: frame i // q (in turn), its (i mod q)-th question."""
        q = self.questions_per_frame
        return self.urls[(i // q) % len(self.urls)], QUESTIONS[i % q % len(QUESTIONS)]

    def client(self):
        import openai

        return openai.OpenAI(base_url=self.base + "/v1", api_key=self.api_key, max_retries=0, timeout=600)


def run_concurrency(w: Workload, concurrency: int) -> tuple[list[Outcome], float]:
    outs, lock, todo = [], threading.Lock(), iter(range(w.num_prompts))

    def worker():
        c = w.client()
        while True:
            with lock:
                i = next(todo, None)
            if i is None:
                return
            o = one_request(c, w.model, *w.request(i), w.max_tokens)
            with lock:
                outs.append(o)

    t0 = time.perf_counter()
    threads = [threading.Thread(target=worker) for _ in range(concurrency)]
    [t.start() for t in threads]
    [t.join() for t in threads]
    return outs, time.perf_counter() - t0


def run_rate(w: Workload, rate: float, seed: int = 0) -> tuple[list[Outcome], float]:
    """Poisson arrivals at `rate` requests/s (inf: all at once), each request on its own thread."""
    rng, outs, lock = random.Random(seed), [], threading.Lock()
    c = w.client()

    def go(i):
        o = one_request(c, w.model, *w.request(i), w.max_tokens)
        with lock:
            outs.append(o)

    t0 = time.perf_counter()
    threads, at = [], 0.0
    for i in range(w.num_prompts):
        if math.isfinite(rate):
            time.sleep(max(0.0, t0 + at - time.perf_counter()))
            at += rng.expovariate(rate)
        t = threading.Thread(target=go, args=(i,))
        t.start()
        threads.append(t)
    [t.join() for t in threads]
    return outs, time.perf_counter() - t0


def _httpx():
    """The HTTP client the openai package ships with: httpx2 (openai 3) or httpx (older)."""
    try:
        import httpx2 as httpx
    except ImportError:
        import httpx
    return httpx


# --- the command -------------------------------------------------------------------------------------------------
def _levels(text: str, kind) -> list:
    from edgevr.errors import EdgevrError

    try:
        vals = [kind(x) for x in str(text).split(",") if x.strip()]
    except ValueError:
        vals = []
    if not vals or any(not v > 0 for v in vals):
        raise EdgevrError(f"expected a comma-separated list of positive numbers, got {text!r}")
    return vals


def add_parser(sub) -> None:
    from edgevr.cliargs import NONNEG, POSITIVE_INT, TOKENS, size_type

    p = sub.add_parser("bench-serve", help="drive a running edgevr serve: TTFT, TPOT, ITL, E2E, goodput",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--url", default="http://127.0.0.1:8000", help="the server (http://HOST:PORT)")
    p.add_argument("--model", default=None, help="the served model to ask (default: the server's default)")
    p.add_argument("--api-key", default=os.environ.get("EDGEVR_API_KEY", "-"))
    load = p.add_mutually_exclusive_group()
    load.add_argument("--concurrency", default=None, help="a sweep of concurrent clients, e.g. 1,2,4 (default 1)")
    load.add_argument("--request-rate", default=None, help="a sweep of Poisson request rates per second, e.g. 0.5,1,inf")
    p.add_argument("--num-prompts", type=POSITIVE_INT, default=16, help="requests per load level")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--frames", default=None, metavar="DIR", help="PNG/JPEG frames to ask about (sorted by name)")
    src.add_argument("--synthetic", type=POSITIVE_INT, default=4, help="this many rendered scenes (default 4)")
    p.add_argument("--size", type=size_type, default=(320, 180), help="synthetic scenes' WIDTHxHEIGHT")
    p.add_argument("--questions-per-frame", type=POSITIVE_INT, default=4)
    p.add_argument("--max-tokens", type=TOKENS, default=16)
    p.add_argument("--no-upload", action="store_true", help="send the image bytes with every request")
    p.add_argument("--slo-ttft-ms", type=NONNEG, default=None)
    p.add_argument("--slo-tpot-ms", type=NONNEG, default=None)
    p.add_argument("--slo-e2el-ms", type=NONNEG, default=None)
    p.add_argument("--warmup", type=NONNEG, default=1, help="requests sent (and not counted) before the sweep")
    p.add_argument("--out", default=None, metavar="FILE.json")
    p.add_argument("--plot", default=None, metavar="FILE.png", help="latency against load (needs matplotlib)")
    p.set_defaults(func=cmd_bench_serve)


def cmd_bench_serve(args) -> int:
    httpx = _httpx()

    from edgevr.benchlib.env import machine_info
    from edgevr.errors import EdgevrError

    base = args.url.rstrip("/")
    headers = {"Authorization": f"Bearer {args.api_key}"}
    try:
        health = httpx.get(base + "/health", timeout=10).json()
    except (httpx.HTTPError, ValueError) as e:
        raise EdgevrError(f"no edgevr server at {base}: {e}") from None
    if health.get("status") != "ok":
        raise EdgevrError(f"the server at {base} is not ready: {health}")
    frames = load_frames(args.frames, args.synthetic, args.size)
    w = Workload(base, args.model, args.api_key, image_urls(base, frames, not args.no_upload, headers),
                 args.questions_per_frame, args.num_prompts, args.max_tokens)
    slo = {k: v for k, v in (("ttft", args.slo_ttft_ms), ("tpot", args.slo_tpot_ms), ("e2el", args.slo_e2el_ms))
           if v is not None}
    for i in range(int(args.warmup)):
        one_request(w.client(), w.model, *w.request(i), 2)
    by_rate = args.request_rate is not None
    levels = _levels(args.request_rate, float) if by_rate else _levels(args.concurrency or "1", int)
    runs = []
    for lv in levels:
        outs, dur = run_rate(w, lv) if by_rate else run_concurrency(w, lv)
        row = {("request_rate" if by_rate else "max_concurrency"): lv if math.isfinite(lv) else "inf",
               **summarize(outs, dur, slo)}
        runs.append(row)
        print(f"{'rate' if by_rate else 'concurrency'} {lv}: {row['completed']} ok, "
              f"{row['request_throughput']} req/s, TTFT p50 {row['median_ttft_ms']} ms, "
              f"E2E p50 {row['median_e2el_ms']} / p99 {row['p99_e2el_ms']} ms, goodput {row['request_goodput']}, "
              f"cache hits {row['cache_hit_rate']}", file=sys.stderr)
    report = dict(command="edgevr " + " ".join(sys.argv[1:]),
                  backend="edgevr", base_url=base, server=health, model=args.model or health.get("model"),
                  machine=dict(machine_info("cpu"), loadavg=os.getloadavg()),
                  workload=dict(frames=len(frames), source=args.frames or f"synthetic {args.size[0]}x{args.size[1]}",
                                questions_per_frame=args.questions_per_frame, num_prompts=args.num_prompts,
                                max_tokens=args.max_tokens, upload_frames=not args.no_upload),
                  slo_ms=slo, runs=runs)
    text = json.dumps(report, indent=2)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")
    else:
        print(text)
    if args.plot:
        plot(runs, "request_rate" if by_rate else "max_concurrency", args.plot)
    return 0


def plot(runs: list[dict], x: str, path: str) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("edgevr bench-serve: no plot (matplotlib is not installed)", file=sys.stderr)
        return
    xs = [r[x] if r[x] != "inf" else float("nan") for r in runs]
    fig, ax = plt.subplots(figsize=(6, 4))
    for key, style in (("median_e2el_ms", "o-"), ("p99_e2el_ms", "o--"), ("median_ttft_ms", "s-"),
                       ("p99_ttft_ms", "s--")):
        ax.plot(xs, [r[key] for r in runs], style, label=key)
    ax.set_xlabel("concurrent clients" if x == "max_concurrency" else "request rate (req/s)")
    ax.set_ylabel("latency (ms)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
