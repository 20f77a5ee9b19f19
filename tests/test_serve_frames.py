"""Serving a camera: frames uploaded once and named by id, the /v1/stream WebSocket (latest frame wins, cancel,
supersede), and several reasoners in one server. Real servers on 127.0.0.1 (a free port), bounded traffic."""

import base64
import json
import threading
import time
from pathlib import Path

import pytest
from conftest import data_url, png, random_image, serving

import openai  # noqa: E402  (the serve extra, part of dev)
from websockets.sync.client import connect  # noqa: E402

try:
    import httpx2 as httpx
except ImportError:
    import httpx

from edgevr.engine import EngineSpec, open_engine  # noqa: E402
from edgevr.framecache import FrameCache  # noqa: E402
from edgevr.serve import parse_reasoners  # noqa: E402
from edgevr.serve.app import ServeConfig  # noqa: E402
from edgevr.serve.protocol import Limits  # noqa: E402
from edgevr.session import Session  # noqa: E402
from edgevr.errors import EdgevrError  # noqa: E402

MODEL = "tiny-qwen2.5-vl"
KEY = "k"
Q = "Who is waiting for the robot?"
AUTH = {"Authorization": f"Bearer {KEY}"}


def msgs(url, text=Q):
    return [{"role": "user", "content": [{"type": "image_url", "image_url": {"url": url}}, {"type": "text", "text": text}]}]


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


@pytest.fixture(scope="module")
def engine():
    return open_engine(EngineSpec(model=MODEL, reasoner="random:1", cache_mb=32))


@pytest.fixture(scope="module")
def server(engine):
    session = Session(engine, model_id=MODEL, max_queue=16, frame_cache=engine.frame_cache)
    cfg = ServeConfig(Limits(max_image_bytes=200_000), api_key=KEY, request_timeout=60, frames_mb=0.1)
    with serving(session, cfg, KEY) as srv:
        yield srv


@pytest.fixture(scope="module")
def client(server):
    return server.client


def upload(server, img, **query):
    return httpx.post(server.url + "/v1/frames", content=png(img), params=query,
                      headers={**AUTH, "Content-Type": "image/png"})


def metric(server, name) -> float:
    for line in httpx.get(server.url + "/metrics").text.splitlines():
        if line.startswith(name + " "):
            return float(line.split()[1])
    raise AssertionError(f"{name} is not in /metrics")


# --- frames as resources -----------------------------------------------------------------------------------------
def test_a_referenced_frame_answers_exactly_like_resending_the_bytes(server, client):
    img = random_image(11, (96, 64))
    r = upload(server, img, frame_id="cam0-1", timestamp="12.5")
    assert r.status_code == 200 and r.json() == {**r.json(), "id": "cam0-1", "object": "frame", "width": 96,
                                                 "height": 64, "timestamp": 12.5}
    sent = client.chat.completions.create(model=MODEL, messages=msgs(data_url(img)), max_tokens=6)
    by_url = client.chat.completions.create(model=MODEL, messages=msgs("edgevr_frame://cam0-1"), max_tokens=6)
    by_ext = client.chat.completions.create(model=MODEL, max_tokens=6, messages=[{"role": "user", "content": Q}],
                                            extra_body={"edgevr": {"frame_id": "cam0-1"}})
    for r in (by_url, by_ext):
        assert r.choices[0].message.content == sent.choices[0].message.content
        assert r.model_extra["edgevr"]["tokens"] == sent.model_extra["edgevr"]["tokens"]
    generated = httpx.post(server.url + "/v1/frames", headers=AUTH, json={"image": data_url(img)}).json()["id"]
    again = client.chat.completions.create(model=MODEL, messages=msgs(f"edgevr_frame://{generated}"), max_tokens=6)
    assert again.model_extra["edgevr"]["tokens"] == sent.model_extra["edgevr"]["tokens"]
    assert httpx.get(server.url + "/v1/frames/cam0-1", headers=AUTH).json()["bytes"] == len(png(img))
    assert httpx.delete(server.url + "/v1/frames/cam0-1", headers=AUTH).json()["deleted"] is True
    with pytest.raises(openai.NotFoundError) as e:
        client.chat.completions.create(model=MODEL, messages=msgs("edgevr_frame://cam0-1"), max_tokens=2)
    assert e.value.body["code"] == "frame_not_found" and set(e.value.body) == {"message", "type", "param", "code"}


def test_the_frame_store_is_a_bounded_lru_counted_in_metrics(server):
    before = {k: metric(server, f"edgevr_frames_{k}_total") for k in ("hits", "misses", "evictions")}
    bound = 0.1 * 2**20  # frames_mb=0.1: three 160x120 frames (57.6 kB decoded each) do not fit together
    for i in range(3):
        assert upload(server, random_image(40 + i, (160, 120)), frame_id=f"lru-{i}").status_code == 200
        assert metric(server, "edgevr_frames_bytes") <= bound
    gone = httpx.get(server.url + "/v1/frames/lru-0", headers=AUTH)
    assert gone.status_code == 404 and gone.json()["error"]["code"] == "frame_not_found"
    assert httpx.get(server.url + "/v1/frames/lru-2", headers=AUTH).status_code == 200
    assert metric(server, "edgevr_frames_evictions_total") >= before["evictions"] + 1
    assert metric(server, "edgevr_frames_misses_total") == before["misses"] + 1
    assert metric(server, "edgevr_frames_hits_total") == before["hits"] + 1


def test_bad_frame_uploads_are_4xx_with_the_openai_error_shape(server):
    for content, ctype, params, status, needle in [
            (b"junk", "image/png", {}, 400, "cannot read image"),
            (b"", "image/png", {}, 400, "empty"),
            (png(random_image(0)), "image/png", {"frame_id": "../etc"}, 400, "frame_id"),
            (png(random_image(0)), "image/png", {"timestamp": "soon"}, 400, "timestamp"),
            (png(random_image(9, (300, 300))), "image/png", {}, 413, "max-image-bytes"),
            (b"{not json", "application/json", {}, 400, "not valid JSON"),
            (json.dumps({"image": "https://x/y.png"}).encode(), "application/json", {}, 400, "never fetched"),
            (json.dumps({"image": data_url(random_image(0)), "who": 1}).encode(), "application/json", {}, 400,
             "unknown field"),
            (b"x", "text/plain", {}, 415, "Content-Type")]:
        r = httpx.post(server.url + "/v1/frames", content=content, params=params,
                       headers={**AUTH, "Content-Type": ctype})
        err = r.json()["error"]
        assert r.status_code == status and needle in err["message"], (needle, r.text)
        assert set(err) == {"message", "type", "param", "code"}
    assert httpx.post(server.url + "/v1/frames", content=png(random_image(0)),
                      headers={"Content-Type": "image/png"}).status_code == 401


# --- the stream endpoint -----------------------------------------------------------------------------------------
def ws_url(server) -> str:
    return server.url.replace("http://", "ws://") + "/v1/stream"


def recv(ws, kinds=("answer", "cancelled", "error")) -> tuple[dict, list]:
    """The next message of one of `kinds`, and the token texts before it."""
    tokens = []
    while True:
        m = json.loads(ws.recv(timeout=60))
        if m["type"] == "token":
            tokens.append(m["text"])
        elif m["type"] in kinds:
            return m, tokens


def test_30_frames_a_second_for_10_s_answers_name_the_newest_frame(server, engine):
    """The issue's acceptance run: 300 frames pushed at 30 fps while questions follow each other; every answer
    names a frame no older than the newest sent before its question, frames that were never taken are counted as
    dropped, nothing queues (one frame per socket; the frame cache within its bound) and memory stays flat."""
    imgs = [random_image(100 + i, (96, 64)) for i in range(12)]
    blobs = [png(im) for im in imgs]
    sent = [0]
    answers = []  # (frames sent before the question, answer message, streamed text)
    rss = []
    with connect(ws_url(server), additional_headers=AUTH, max_size=2**22) as ws:
        assert json.loads(ws.recv(timeout=30))["type"] == "ready"

        def camera():
            t0 = time.perf_counter()
            for i in range(300):
                time.sleep(max(0.0, t0 + i / 30 - time.perf_counter()))
                ws.send(json.dumps({"type": "frame", "frame_id": f"f{i}", "timestamp": i / 30,
                                    "image": "data:image/png;base64," + base64.b64encode(blobs[i % 12]).decode()})
                        if i % 2 else blobs[i % 12])
                sent[0] = i + 1

        cam = threading.Thread(target=camera)
        cam.start()
        while sent[0] == 0:
            time.sleep(0.005)
        while cam.is_alive() or not answers or answers[-1][0] < 300:
            k = sent[0]
            ws.send(json.dumps({"type": "question", "text": Q, "max_tokens": 4, "id": f"q{len(answers)}"}))
            m, toks = recv(ws)
            assert m["type"] == "answer", m
            answers.append((k, m, "".join(toks)))
            if len(answers) == 5:
                rss.append(rss_mb())
            assert server.session.frame_cache.bytes <= server.session.frame_cache.max_bytes
        cam.join()
        rss.append(rss_mb())
        # a burst: frames that arrive before a question takes one replace each other and are counted as dropped
        # (at 30 fps a fast machine may answer between every two frames and drop none)
        for i in range(3):
            ws.send(blobs[i])
        ws.send(json.dumps({"type": "question", "text": Q, "max_tokens": 2}))
        burst, _ = recv(ws)
    assert len(answers) >= 10
    for k, m, text in answers:
        assert m["frame_seq"] >= k  # never older than the newest frame at the question's start
        assert m["frame_id"] == (f"f{m['frame_seq'] - 1}" if m["frame_seq"] % 2 == 0 else f"seq-{m['frame_seq']}")
        assert text == m["text"] and m["finish_reason"] in ("stop", "length")
    last = answers[-1][1]["frames"]
    assert last["received"] == 300 and last["dropped"] == 300 - last["taken"] - last["fresh"] >= 0
    assert burst["frame_seq"] == 303 and burst["frames"]["dropped"] == last["dropped"] + last["fresh"] + 2
    assert last["taken"] == len({m["frame_seq"] for _, m, _ in answers})
    for _, m, _ in answers[::max(1, len(answers) // 4)]:  # the answer is the one about that frame
        ref = engine.answer(imgs[(m["frame_seq"] - 1) % 12], Q, max_new_tokens=4)
        assert m["tokens"] == ref.tokens
    assert rss[-1] - rss[0] < 100  # MB: the frames went nowhere
    assert metric(server, "edgevr_stream_frames_dropped_total") >= last["dropped"]


def test_cancel_supersede_and_bad_messages_on_the_stream(server):
    img = random_image(7, (96, 64))
    with connect(ws_url(server), additional_headers=AUTH) as ws:
        assert json.loads(ws.recv(timeout=30))["type"] == "ready"
        for bad, needle in [("{nope", "JSON object"), (json.dumps({"type": "dance"}), "unknown message type"),
                            (json.dumps({"type": "question", "text": " "}), "non-empty"),
                            (json.dumps({"type": "question", "text": Q, "max_tokens": 0}), "max_tokens"),
                            (json.dumps({"type": "question", "text": Q, "mode": "fast"}), "unknown mode"),
                            (json.dumps({"type": "frame", "image": "data:image/gif;base64,R0lGODdh"}), "unsupported"),
                            (json.dumps({"type": "frame", "image": data_url(img), "timestamp": float("nan")}),
                             "finite"),
                            (b"not an image", "not a PNG or JPEG")]:
            ws.send(bad)
            m, _ = recv(ws, ("error",))
            assert needle in m["error"]["message"] and set(m["error"]) == {"message", "type", "param", "code"}
        ws.send(png(img))
        ws.send(json.dumps({"type": "question", "text": Q, "max_tokens": 400, "id": "long"}))
        ws.send(json.dumps({"type": "question", "text": Q, "max_tokens": 3, "id": "short"}))
        m, _ = recv(ws, ("cancelled", "answer"))
        assert m == {"type": "cancelled", "question_id": "long", "reason": "superseded"}
        m, _ = recv(ws)
        assert m["type"] == "answer" and m["question_id"] == "short" and m["frame_seq"] == 1
        ws.send(json.dumps({"type": "question", "text": Q, "max_tokens": 400, "id": "stop-me"}))
        first = json.loads(ws.recv(timeout=60))
        assert first["type"] == "token" and first["question_id"] == "stop-me"
        ws.send(json.dumps({"type": "cancel"}))
        m, _ = recv(ws)
        assert m == {"type": "cancelled", "question_id": "stop-me", "reason": "cancel"}
        ws.send(json.dumps({"type": "question", "text": Q, "max_tokens": 400, "id": "gone"}))
        assert json.loads(ws.recv(timeout=60))["type"] == "token"
    for _ in range(2000):  # the socket closed mid-answer: the engine stops at its next boundary
        if server.session.in_flight() == 0:
            break
        time.sleep(0.01)
    assert server.session.in_flight() == 0
    with connect(ws_url(server)) as ws:  # no key: one error message, then the socket closes
        m = json.loads(ws.recv(timeout=30))
        assert m["type"] == "error" and m["error"]["code"] == "invalid_api_key"


# --- several reasoners ---------------------------------------------------------------------------------------------
def test_two_reasoners_in_one_server_the_model_picks_one_and_they_never_share_pass1_work():
    cache = FrameCache.from_mb(32)
    a = open_engine(EngineSpec(model=MODEL, reasoner="random:1"), frame_cache=cache)
    b = open_engine(EngineSpec(model=MODEL, reasoner="random:2"), bb=a.bb, frame_cache=cache)
    lock = threading.Lock()
    sessions = {"r1": Session(a, model_id="r1", warmup=False, engine_lock=lock),
                "r2": Session(b, model_id="r2", warmup=False, engine_lock=lock)}
    img, q = random_image(7, (96, 64)), "Who wants help?"
    alone = {name: open_engine(EngineSpec(model=MODEL, reasoner=r), bb=a.bb).answer(img, q, max_new_tokens=8).tokens
             for name, r in (("r1", "random:1"), ("r2", "random:2"))}
    assert alone["r1"] != alone["r2"]
    with serving(sessions) as srv:
        c = srv.client
        assert [m.id for m in c.models.list().data] == ["r1", "r2"]
        fid = httpx.post(srv.url + "/v1/frames", content=png(img), headers={"Content-Type": "image/png"}).json()["id"]
        for name in ("r1", "r2", "r1", "r2"):
            r = c.chat.completions.create(model=name, messages=msgs(f"edgevr_frame://{fid}", q), max_tokens=8)
            assert r.model == name and r.model_extra["edgevr"]["tokens"] == alone[name]
        with pytest.raises(openai.NotFoundError) as e:
            c.chat.completions.create(model="r3", messages=msgs(data_url(img)), max_tokens=2)
        assert "'r1', 'r2'" in e.value.body["message"]


def test_reasoner_flags_name_several_reasoners_and_keep_the_bare_form():
    assert parse_reasoners(["auto"]) == [(None, "auto")]
    assert parse_reasoners(["random:3"]) == [(None, "random:3")]
    assert parse_reasoners(["a=random:1", "b=runs/r2", "runs/x=y"]) == [("a", "random:1"), ("b", "runs/r2"),
                                                                         (None, "runs/x=y")]
    for bad, needle in [(["x", "y"], "at most one"), (["a=1", "a=2"], "given twice"), (["a="], "NAME=DIR")]:
        with pytest.raises(EdgevrError, match=needle):
            parse_reasoners(bad)


def test_bench_serve_reports_vllm_metric_names_and_the_machine(server, tmp_path):
    from edgevr.cli import main

    out = tmp_path / "b.json"
    assert main(["bench-serve", "--url", server.url, "--api-key", KEY, "--concurrency", "1,2", "--num-prompts", "4",
                 "--synthetic", "2", "--size", "96x64", "--questions-per-frame", "2", "--max-tokens", "4",
                 "--slo-e2el-ms", "60000", "--out", str(out), "--plot", str(tmp_path / "b.png")]) == 0
    rep = json.loads(out.read_text())
    assert rep["machine"]["cpu_features"] is not None and rep["machine"]["cpus"] >= 1
    assert [r["max_concurrency"] for r in rep["runs"]] == [1, 2]
    for r in rep["runs"]:
        for name in ("completed", "duration", "request_throughput", "output_throughput", "request_goodput",
                     "mean_ttft_ms", "median_ttft_ms", "p90_ttft_ms", "p99_ttft_ms", "mean_tpot_ms", "median_tpot_ms",
                     "p99_tpot_ms", "mean_itl_ms", "median_itl_ms", "p99_itl_ms", "mean_e2el_ms", "median_e2el_ms",
                     "p90_e2el_ms", "p99_e2el_ms", "cache_hit_rate"):
            assert name in r, name
        assert r["completed"] == 4 and r["failed"] == 0 and r["median_ttft_ms"] <= r["median_e2el_ms"]
        assert r["request_goodput"] == r["request_throughput"]  # every request met a 60 s SLO
        assert r["cache_hit_rate"] >= 0.5  # the second question about each frame reuses its pass-1 work
    assert (tmp_path / "b.png").stat().st_size > 0


def test_percentiles_interpolate_like_numpy():
    from edgevr.serve.bench import percentile

    assert percentile([1, 2, 3, 4], 50) == 2.5 and percentile([5], 99) == 5 and percentile([0, 10], 90) == 9
