"""edgevr serve under load, on localhost: the official openai client as the load generator.

    python benchmarks/bench_serve.py [--model small-qwen2.5-vl] [--size 640x360] [--requests 12] [--soak 60]
                                     [--clients 1,2,4,8] [--out benchmarks/results]

Measures (bounded request counts, 127.0.0.1 only):
  1. 1/2/4/8 concurrent clients (--max-batch 1, --max-queue 4): p50/p99 latency, requests/s, 429s, against
     answering the same requests one by one in this process (Session.answer, no HTTP);
  2. micro-batching: 4 clients with --max-batch 4 vs the same server with --max-batch 1 and vs sequential;
  3. the frame cache: k = 1..4 questions about one frame, cache on vs off (goal: questions after the first
     <= 0.45x the first's latency; tokens must be equal);
  4. a bounded soak: --soak requests from 2 clients, RSS of this process before/after.
The server (uvicorn in a thread) and the clients share this process. Writes serve.json and serve.md.
"""

from __future__ import annotations

import argparse
import base64
import io
import json
import os
import platform
import statistics
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

import openai  # noqa: E402
from PIL import Image  # noqa: E402

from edgevr.serve.app import ServeConfig, ServerThread, build_app  # noqa: E402
from edgevr.serve.protocol import Limits  # noqa: E402
from edgevr.session import Session  # noqa: E402

PROMPT = "Is it safe for the robot to pass between the two people on the left?"
QUESTIONS = [PROMPT, "Who is waiting for the robot?", "Which way should the robot turn?", "Is anyone upset?"]


def frame(seed: int, size) -> Image.Image:
    return Image.fromarray(np.random.RandomState(seed).randint(0, 255, (size[1], size[0], 3), dtype=np.uint8))


def data_url(img) -> str:
    buf = io.BytesIO()
    img.save(buf, "PNG")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def pct(xs, q) -> float | None:
    if not xs:
        return None
    xs = sorted(xs)
    return round(xs[min(len(xs) - 1, int(round(q / 100 * (len(xs) - 1))))], 1)


def summary(lat_ms: list, wall_s: float, n_429: int = 0) -> dict:
    return dict(n=len(lat_ms), p50_ms=pct(lat_ms, 50), p99_ms=pct(lat_ms, 99),
                req_per_s=round(len(lat_ms) / wall_s, 3) if wall_s else None, n_429=n_429, wall_s=round(wall_s, 2))


def load_clients(url: str, urls: list, clients: int, n: int, max_tokens: int, model: str) -> dict:
    """n requests spread over `clients` threads, each sending its next request when the last one is answered."""
    lat, n429, lock = [], [0], threading.Lock()
    todo = iter(range(n))

    def worker():
        c = openai.OpenAI(base_url=url + "/v1", api_key="x", max_retries=0, timeout=300)
        while True:
            with lock:
                i = next(todo, None)
            if i is None:
                return
            msgs = [{"role": "user", "content": [{"type": "image_url", "image_url": {"url": urls[i % len(urls)]}},
                                                 {"type": "text", "text": PROMPT}]}]
            t = time.perf_counter()
            try:
                c.chat.completions.create(model=model, messages=msgs, max_tokens=max_tokens)
                with lock:
                    lat.append((time.perf_counter() - t) * 1e3)
            except openai.RateLimitError:
                with lock:
                    n429[0] += 1
                time.sleep(0.05)

    t0 = time.perf_counter()
    threads = [threading.Thread(target=worker) for _ in range(clients)]
    [t.start() for t in threads]
    [t.join() for t in threads]
    return summary(lat, time.perf_counter() - t0, n429[0])


def serve(session: Session, **limits):
    return ServerThread(build_app(ServeConfig(Limits(**limits), request_timeout=600), session=session))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="small-qwen2.5-vl")
    ap.add_argument("--size", default="640x360")
    ap.add_argument("--mode", default="loop")
    ap.add_argument("--max-new-tokens", type=int, default=8)
    ap.add_argument("--requests", type=int, default=12, help="requests per concurrency level")
    ap.add_argument("--clients", default="1,2,4,8")
    ap.add_argument("--soak", type=int, default=60, help="requests in the soak")
    ap.add_argument("--out", default="benchmarks/results")
    args = ap.parse_args()
    size = tuple(int(x) for x in args.size.split("x"))
    imgs = [frame(i, size) for i in range(8)]
    urls = [data_url(im) for im in imgs]
    out = dict(command="python " + " ".join(sys.argv), model=args.model, size=args.size, mode=args.mode,
               max_new_tokens=args.max_new_tokens, machine=dict(platform=platform.platform(),
                                                               cpus=os.cpu_count(), loadavg_start=os.getloadavg()),
               note="server and clients in one process; the load averages say how busy the machine was; "
                    "latencies vary run to run")
    t_load = time.perf_counter()
    rss0 = rss_mb()
    base = Session.load(args.model, max_batch=1, max_queue=4)
    engine = base.engine
    out["load_and_warmup_s"] = round(time.perf_counter() - t_load, 2)
    print(f"loaded {args.model} in {out['load_and_warmup_s']} s", file=sys.stderr)

    # 1. sequential in-process vs 1/2/4/8 HTTP clients
    lat = []
    t0 = time.perf_counter()
    for i in range(args.requests):
        t = time.perf_counter()
        base.answer(imgs[i % len(imgs)], PROMPT, mode=args.mode, max_new_tokens=args.max_new_tokens)
        lat.append((time.perf_counter() - t) * 1e3)
    out["sequential_in_process"] = seq = summary(lat, time.perf_counter() - t0)
    print("sequential", seq, file=sys.stderr)
    out["clients"] = {}
    with serve(base, default_mode=args.mode) as srv:
        for c in [int(x) for x in args.clients.split(",")]:
            r = load_clients(srv.url, urls, c, args.requests, args.max_new_tokens, base.model_id)
            out["clients"][str(c)] = r
            print(f"{c} clients", r, file=sys.stderr)

    # 2. micro-batching at 4 clients (same frame size: one layout)
    batched = Session(engine, model_id=base.model_id, max_batch=4, batch_wait_ms=10, max_queue=16, warmup=False)
    with serve(batched, default_mode=args.mode) as srv:
        rb = load_clients(srv.url, urls, 4, args.requests, args.max_new_tokens, base.model_id)
    batched.close()
    rb["batches"], rb["batched_requests"] = batched.stats["batches"], batched.stats["batched_requests"]
    unbatched = out["clients"].get("4")
    out["micro_batching_4_clients"] = dict(
        max_batch_4=rb, max_batch_1=unbatched,
        x_sequential_throughput=round(rb["req_per_s"] / seq["req_per_s"], 2) if rb["req_per_s"] else None,
        goal_x=1.5)
    print("batched", out["micro_batching_4_clients"], file=sys.stderr)

    # 3. frame cache: k questions about one frame
    from edgevr.framecache import FrameCache  # noqa: F401  (the loop driver's exact cache)

    cached = Session.load(args.model, cache_mb=512, warmup=False)
    cached.answer(imgs[7], PROMPT, mode=args.mode, max_new_tokens=2)  # warm this engine on another frame
    rows = []
    for k, q in enumerate(QUESTIONS):
        a_on = cached.answer(imgs[0], q, mode=args.mode, max_new_tokens=args.max_new_tokens)
        a_off = base.answer(imgs[0], q, mode=args.mode, max_new_tokens=args.max_new_tokens)
        rows.append(dict(k=k + 1, cache_on_ms=a_on.timings_ms["total"], cache_off_ms=a_off.timings_ms["total"],
                         cache_hit=a_on.cache_hit, tokens_equal=a_on.tokens == a_off.tokens,
                         stages_on={s: a_on.timings_ms.get(s) for s in ("vision", "pass1", "reasoner+reencode",
                                                                         "pass2", "decode")}))
    first = rows[0]["cache_on_ms"]
    for r in rows:
        r["x_first"] = round(r["cache_on_ms"] / first, 3)
    out["frame_cache"] = dict(rows=rows, cache_bytes=cached.cache_bytes(), goal_x_first_after_first=0.45)
    cached.close()
    print("cache", rows, file=sys.stderr)

    # 4. bounded soak
    soak = Session(engine, model_id=base.model_id, max_batch=4, batch_wait_ms=10, max_queue=16, warmup=False)
    rss_before = rss_mb()
    with serve(soak, default_mode=args.mode) as srv:
        rs = load_clients(srv.url, urls, 2, args.soak, args.max_new_tokens, base.model_id)
    soak.close()
    rs.update(rss_before_mb=round(rss_before, 1), rss_after_mb=round(rss_mb(), 1), rss_at_start_mb=round(rss0, 1))
    out["soak"] = rs
    print("soak", rs, file=sys.stderr)
    base.close()
    out["machine"]["loadavg_end"] = os.getloadavg()

    od = Path(args.out)
    od.mkdir(parents=True, exist_ok=True)
    (od / "serve.json").write_text(json.dumps(out, indent=2))
    md = [f"# edgevr serve on {args.model} ({args.size}, mode {args.mode}, {args.max_new_tokens} new tokens)", "",
          f"`{out['command']}` — {out['note']}; load average {out['machine']['loadavg_start'][0]:.1f} at start, "
          f"{out['machine']['loadavg_end'][0]:.1f} at the end.", "",
          "| setting | n | p50 ms | p99 ms | req/s | 429s |", "|---|---|---|---|---|---|",
          f"| sequential, in process | {seq['n']} | {seq['p50_ms']} | {seq['p99_ms']} | {seq['req_per_s']} | - |"]
    for c, r in out["clients"].items():
        md.append(f"| {c} openai clients, max-batch 1, max-queue 4 | {r['n']} | {r['p50_ms']} | {r['p99_ms']} | "
                  f"{r['req_per_s']} | {r['n_429']} |")
    md.append(f"| 4 clients, max-batch 4 | {rb['n']} | {rb['p50_ms']} | {rb['p99_ms']} | {rb['req_per_s']} | "
              f"{rb['n_429']} |")
    md += ["", f"Micro-batching: {out['micro_batching_4_clients']['x_sequential_throughput']}x the sequential "
               f"throughput (goal 1.5x); {rb['batched_requests']} of {rb['n']} requests went in "
               f"{rb['batches']} batches.", "",
           "| question k about one frame | cache on ms | cache off ms | on / first | hit | tokens equal |",
           "|---|---|---|---|---|---|"]
    for r in rows:
        md.append(f"| {r['k']} | {r['cache_on_ms']:.1f} | {r['cache_off_ms']:.1f} | {r['x_first']} | "
                  f"{r['cache_hit']} | {r['tokens_equal']} |")
    md += ["", f"Soak: {rs['n']} requests from 2 clients (max-batch 4), {rs['req_per_s']} req/s, p99 {rs['p99_ms']} ms, "
               f"RSS {rs['rss_before_mb']} -> {rs['rss_after_mb']} MB.", ""]
    (od / "serve.md").write_text("\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    main()
