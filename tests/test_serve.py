"""edgevr serve: the real server (uvicorn on 127.0.0.1, a free port) driven by the official openai client."""

import base64
import json
import logging
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from conftest import data_url, png, random_image, serving

import openai  # noqa: E402  (the serve extra, part of dev)
try:  # the HTTP client the openai package ships with: httpx2 (openai 3) or httpx (older)
    import httpx2 as httpx
except ImportError:
    import httpx

from edgevr.cli import main  # noqa: E402
from edgevr.serve.app import ServeConfig  # noqa: E402
from edgevr.serve.protocol import Limits  # noqa: E402
from edgevr.session import Session  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MODEL = "tiny-qwen2.5-vl"
KEY = "test-key"
PROMPT = "Who is waiting for the robot?"


def user(url, text=PROMPT):
    parts = [{"type": "image_url", "image_url": {"url": url}}] if url else []
    return [{"role": "user", "content": parts + ([{"type": "text", "text": text}] if text is not None else [])}]


@pytest.fixture(scope="module")
def image_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("images")
    random_image(3, (96, 64)).save(d / "frame.png")
    return d


@pytest.fixture(scope="module")
def engine():
    from edgevr.runtime import Engine

    return Engine.load(MODEL)


@pytest.fixture(scope="module")
def server(engine, image_dir):
    session = Session(engine, model_id=MODEL, max_batch=4, batch_wait_ms=100, max_queue=16)
    cfg = ServeConfig(Limits(max_image_bytes=100_000, image_dirs=[str(image_dir)]), api_key=KEY, request_timeout=60)
    with serving(session, cfg, KEY) as srv:
        yield srv


@pytest.fixture(scope="module")
def client(server):
    return server.client


def ask(client, img, text=PROMPT, **kw):
    return client.chat.completions.create(model=MODEL, messages=user(data_url(img), text), **kw)


def test_health_models_and_metrics(server, client):
    assert httpx.get(server.url + "/health").json()["status"] == "ok"
    assert [m.id for m in client.models.list().data] == [MODEL]
    ask(client, random_image(0, (96, 64)), max_tokens=3)
    text = httpx.get(server.url + "/metrics").text
    for needle in ('edgevr_requests_total{status="200"}', "edgevr_queue_depth", 'edgevr_stage_seconds_bucket',
                   'stage="vision"', 'stage="total"', "edgevr_frame_cache_bytes", "edgevr_frame_cache_hits_total"):
        assert needle in text, needle


def test_answer_equals_edgevr_run(client, tmp_path, capsys):
    img = random_image(1, (96, 64))
    (tmp_path / "f.png").write_bytes(png(img))
    for mode in ("loop", "baseline", "adaptive"):
        assert main(["run", "--model", MODEL, "--image", str(tmp_path / "f.png"), "--prompt", PROMPT, "--mode", mode,
                     "--max-new-tokens", "6", "--json"]) == 0
        ref = json.loads(capsys.readouterr().out)
        r = ask(client, img, max_tokens=6, extra_body={"edgevr": {"mode": mode}})
        ext = r.model_extra["edgevr"]
        assert r.choices[0].message.content == ref["answer"] and ext["tokens"] == ref["tokens"]
        assert ext["mode"] == ref["mode"] == mode and ext["skipped_pass2"] == ref["skipped_pass2"]
        assert abs(ext["first_token_prob"] - ref["first_token_prob"]) < 1e-6
        assert {"vision", "pass1", "decode", "queue", "total"} <= set(ext["timings_ms"]) and "cache_hit" in ext
        assert r.usage.completion_tokens == len(ref["tokens"]) and r.usage.prompt_tokens > 0
        assert r.usage.total_tokens == r.usage.prompt_tokens + r.usage.completion_tokens
        assert r.choices[0].finish_reason in ("stop", "length") and r.object == "chat.completion"


def test_streamed_deltas_concatenate_to_the_answer(client):
    img = random_image(2, (96, 64))
    plain = ask(client, img, max_tokens=12)
    chunks = list(ask(client, img, max_tokens=12, stream=True, stream_options={"include_usage": True}))
    assert all(c.object == "chat.completion.chunk" for c in chunks)
    deltas = [c.choices[0].delta.content for c in chunks if c.choices and c.choices[0].delta.content]
    assert len(deltas) > 1  # token by token, not one piece at the end
    assert "".join(deltas) == plain.choices[0].message.content
    finals = [c for c in chunks if c.choices and c.choices[0].finish_reason]
    assert len(finals) == 1 and finals[0].choices[0].finish_reason == plain.choices[0].finish_reason
    assert finals[0].model_extra["edgevr"]["tokens"] == plain.model_extra["edgevr"]["tokens"]
    assert chunks[-1].choices == [] and chunks[-1].usage.completion_tokens == plain.usage.completion_tokens


def test_concurrent_requests_each_equal_their_one_by_one_answer(client, engine):
    imgs = [random_image(30 + i, (96, 64)) for i in range(8)]
    out = [None] * len(imgs)

    def go(i):
        out[i] = ask(client, imgs[i], max_tokens=5)

    threads = [threading.Thread(target=go, args=(i,)) for i in range(len(imgs))]
    [t.start() for t in threads]
    [t.join() for t in threads]
    for img, r in zip(imgs, out):
        assert r.model_extra["edgevr"]["tokens"] == engine.answer(img, PROMPT, "loop", max_new_tokens=5).tokens
    assert max(r.model_extra["edgevr"]["batch_size"] for r in out) > 1  # the same layout went through answer_batch


def test_local_paths_only_under_image_dir(client, image_dir, tmp_path):
    from PIL import Image

    img = Image.open(image_dir / "frame.png").convert("RGB")
    ref = ask(client, img, max_tokens=4).model_extra["edgevr"]["tokens"]
    for url in (str(image_dir / "frame.png"), "frame.png", (image_dir / "frame.png").as_uri()):
        r = client.chat.completions.create(model=MODEL, messages=user(url), max_tokens=4)
        assert r.model_extra["edgevr"]["tokens"] == ref
    random_image(0).save(tmp_path / "outside.png")
    for url in (str(tmp_path / "outside.png"), str(image_dir / ".." / "outside.png")):
        with pytest.raises(openai.PermissionDeniedError):
            client.chat.completions.create(model=MODEL, messages=user(url), max_tokens=4)


def _bad(client, **kw):
    with pytest.raises(openai.BadRequestError) as e:
        client.chat.completions.create(model=MODEL, **kw)
    body = e.value.body
    assert set(body) >= {"message", "type"} and body["type"] == "invalid_request_error"
    assert "Traceback" not in json.dumps(body)
    return body["message"]


def test_bad_requests_are_400_with_an_error_object(client, server, caplog):
    caplog.set_level(logging.INFO)
    img = random_image(0)
    assert "no image" in _bad(client, messages=user(None))
    assert "empty" in _bad(client, messages=user(data_url(img), "   "))
    assert "cannot read image" in _bad(client, messages=user("data:image/png;base64," + base64.b64encode(b"junk").decode()))
    assert "base64" in _bad(client, messages=user("data:image/png;base64,!!!notbase64"))
    assert "unsupported image type" in _bad(client, messages=user("data:image/gif;base64,R0lGODdh"))
    assert "never fetched" in _bad(client, messages=user("https://example.com/frame.png"))
    assert "unknown mode" in _bad(client, messages=user(data_url(img)), extra_body={"edgevr": {"mode": "fast"}})
    assert "tau" in _bad(client, messages=user(data_url(img)), extra_body={"edgevr": {"tau": 3}})
    assert "one user turn" in _bad(client, messages=user(data_url(img)) * 2)
    assert "max_tokens" in _bad(client, messages=user(data_url(img)), max_tokens=0)
    r = httpx.post(server.url + "/v1/chat/completions", content=b"{not json",
                   headers={"Authorization": f"Bearer {KEY}", "Content-Type": "application/json"})
    assert r.status_code == 400 and "not valid JSON" in r.json()["error"]["message"]
    with pytest.raises(openai.NotFoundError):
        client.chat.completions.create(model="gpt-4o", messages=user(data_url(img)))
    logged = [rec for rec in caplog.records if rec.name.startswith(("edgevr", "uvicorn"))]
    assert any(" 400 " in rec.getMessage() for rec in logged)
    assert not any(rec.exc_info or "Traceback" in rec.getMessage() for rec in logged)
    assert ask(client, img, max_tokens=2).choices  # still serving


def test_api_key_is_required(server):
    img = random_image(0)
    for key in ("wrong", ""):
        c = openai.OpenAI(base_url=server.url + "/v1", api_key=key or "x", max_retries=0,
                          default_headers={} if key else {"Authorization": ""})
        with pytest.raises(openai.AuthenticationError):
            c.chat.completions.create(model=MODEL, messages=user(data_url(img)))
    assert httpx.get(server.url + "/v1/models").status_code == 401
    assert httpx.get(server.url + "/health").status_code == 200  # health needs no key


def test_image_too_large_is_413(client, server):
    big = random_image(9, (300, 300))  # ~270 kB of PNG noise > --max-image-bytes 100000
    with pytest.raises(openai.APIStatusError) as e:
        ask(client, big, max_tokens=2)
    assert e.value.status_code == 413 and "max-image-bytes" in e.value.body["message"]
    r = httpx.post(server.url + "/v1/chat/completions", content=b"x" * 2_000_000,  # past the body cap (4/3 of the image limit + 1 MiB)
                   headers={"Authorization": f"Bearer {KEY}", "Content-Type": "application/json"})
    assert r.status_code == 413


def test_disconnect_mid_stream_then_the_next_request_succeeds(server, client):
    img = random_image(4, (96, 64))
    body = {"model": MODEL, "messages": user(data_url(img)), "max_tokens": 400, "stream": True}
    before = server.session.stats["cancelled"]
    with httpx.stream("POST", server.url + "/v1/chat/completions", json=body, timeout=60,
                      headers={"Authorization": f"Bearer {KEY}"}) as r:
        assert r.status_code == 200
        lines = r.iter_lines()
        got = [next(lines) for _ in range(6)]  # the role chunk and a few tokens, then hang up
        assert got[0].startswith("data: ")
    t = time.monotonic()
    while server.session.in_flight() and time.monotonic() - t < 20:
        time.sleep(0.02)
    assert server.session.in_flight() == 0 and server.session.stats["cancelled"] > before
    assert ask(client, img, max_tokens=3).choices[0].finish_reason in ("stop", "length")
    assert "edgevr_client_disconnects_total 1.0" in httpx.get(server.url + "/metrics").text


def test_full_queue_is_429_with_retry_after(engine):
    session = Session(engine, model_id=MODEL, max_batch=1, max_queue=1, warmup=False)
    with serving(session) as srv:
        c = srv.client
        img = random_image(5, (96, 64))
        codes, retry = [], []
        barrier = threading.Barrier(6)

        def go():
            barrier.wait()
            try:
                ask(c, img, max_tokens=64)
                codes.append(200)
            except openai.RateLimitError as e:
                codes.append(429)
                retry.append(e.response.headers.get("retry-after"))

        threads = [threading.Thread(target=go) for _ in range(6)]
        [t.start() for t in threads]
        [t.join() for t in threads]
        assert 429 in codes and 200 in codes and len(codes) == 6
        assert all(r is not None and int(r) >= 1 for r in retry)
        assert "edgevr_requests_total{status=\"429\"}" in httpx.get(srv.url + "/metrics").text


def test_cache_on_equals_cache_off(client):
    cached = Session.load(MODEL, cache_mb=32, warmup=False)
    with serving(cached) as srv:
        c = srv.client
        img = random_image(6, (96, 64))
        for i, q in enumerate([PROMPT, "Where is the door?", "Is anyone sad?"]):
            on, off = ask(c, img, q, max_tokens=5), ask(client, img, q, max_tokens=5)
            assert on.model_extra["edgevr"]["tokens"] == off.model_extra["edgevr"]["tokens"]
            assert on.model_extra["edgevr"]["cache_hit"] == (i > 0) and not off.model_extra["edgevr"]["cache_hit"]
        metrics = httpx.get(srv.url + "/metrics").text
        assert "edgevr_frame_cache_hits_total 2.0" in metrics and "edgevr_frame_cache_bytes 0.0" not in metrics


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_sigterm_drains_in_flight_requests_and_exits(tmp_path):
    port = _free_port()
    log = open(tmp_path / "serve.log", "w+")
    p = subprocess.Popen([sys.executable, "-m", "edgevr", "serve", "--model", MODEL, "--port", str(port),
                          "--threads", "1"], stdout=log, stderr=subprocess.STDOUT, cwd=ROOT,
                         env={**os.environ, "HF_HUB_OFFLINE": "1"})
    try:
        url = f"http://127.0.0.1:{port}"
        t = time.monotonic()
        while time.monotonic() - t < 90:
            try:
                if httpx.get(url + "/health", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert p.poll() is None, (tmp_path / "serve.log").read_text()
            time.sleep(0.2)
        c = openai.OpenAI(base_url=url + "/v1", api_key="x", max_retries=0, timeout=60)
        out = {}
        th = threading.Thread(target=lambda: out.update(r=ask(c, random_image(7, (96, 64)), max_tokens=300)))
        th.start()
        while "edgevr_in_flight 1.0" not in httpx.get(url + "/metrics").text:
            time.sleep(0.01)
        p.send_signal(signal.SIGTERM)
        th.join(60)
        assert p.wait(60) == 0
        assert out["r"].usage.completion_tokens > 0  # the request in flight was answered before the exit
    finally:
        if p.poll() is None:
            p.kill()
    text = (tmp_path / "serve.log").read_text()
    assert "Traceback" not in text and "200" in text


def test_sampling_parameters_are_checked_like_the_openai_api(client, server):
    img = random_image(0)
    msgs = user(data_url(img))
    assert "'temperature' must be a number between 0 and 2, got -5" in _bad(client, messages=msgs, temperature=-5)
    assert "'temperature' must be a number" in _bad(client, messages=msgs, extra_body={"temperature": "hot"})
    assert "'top_p' must be a number between 0 and 1, got 7" in _bad(client, messages=msgs, top_p=7)
    assert "'presence_penalty'" in _bad(client, messages=msgs, presence_penalty=3)
    assert "'stop'" in _bad(client, messages=msgs, extra_body={"stop": [1, 2]})
    assert ask(client, img, max_tokens=2, temperature=0.7, top_p=0.9, seed=3, stop=["\n"]).choices  # valid: greedy


def test_text_no_tokenizer_can_take_is_400_not_500(server, image_dir):
    headers = {"Authorization": f"Bearer {KEY}", "Content-Type": "application/json"}
    url = data_url(random_image(0))
    for body, needle in [
            ('{"messages": [{"role": "user", "content": [{"type": "image_url", "image_url": {"url": "%s"}}, '
             '{"type": "text", "text": "who \\ud800 waits?"}]}]}' % url, "lone surrogate"),
            ('{"messages": [{"role": "user", "content": [{"type": "image_url", "image_url": {"url": '
             '"frame\\u0000.png"}}, {"type": "text", "text": "who waits?"}]}]}', "NUL")]:
        r = httpx.post(server.url + "/v1/chat/completions", content=body.encode(), headers=headers)
        assert r.status_code == 400 and needle in r.json()["error"]["message"], r.text


def test_every_error_status_is_an_openai_error_object(server):
    headers = {"Authorization": f"Bearer {KEY}"}
    for method, path, status in [("GET", "/nope", 404), ("GET", "/v1/chat/completions", 405),
                                 ("DELETE", "/v1/models", 405)]:
        r = httpx.request(method, server.url + path, headers=headers)
        err = r.json()["error"]
        assert r.status_code == status and set(err) == {"message", "type", "param", "code"}, r.text
    models = httpx.get(server.url + "/v1/models", headers=headers).json()["data"][0]["edgevr"]
    assert models["decoding"] == "greedy" and "frame_cache_mb" in models


def test_serve_refuses_what_cannot_run_in_one_line(capsys):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        rc = main(["serve", "--model", MODEL, "--port", str(busy.getsockname()[1])])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "is the port in use?" in err[0]
    rc = main(["serve", "--model", MODEL, "--port", str(_free_port()), "--max-tokens", "8000", "--no-warmup"])
    err = [x for x in capsys.readouterr().err.strip().splitlines() if x.startswith("edgevr")]
    assert rc == 2 and err == [e for e in err if "--max-tokens 8000 does not fit the model's context" in e] and err


def test_a_huge_prompt_is_refused_before_the_queue_and_never_reaches_the_engine(client, server):
    img = random_image(0)
    before = dict(server.session.stats)
    assert "300000 bytes, more than this server's limit of 262144" in _bad(client, messages=user(data_url(img),
                                                                                                 "x" * 300_000))
    session = Session(server.session.engine, model_id=MODEL, max_prompt_tokens=20, warmup=False)
    try:
        with pytest.raises(Exception, match="more than the limit of 20 \\(--max-prompt-tokens\\)"):
            session.submit(img, "What is everyone in this scene doing right now?", max_new_tokens=2)
        with pytest.raises(Exception, match="does not fit the model's context"):
            session.submit(img, "Who waits?", max_new_tokens=4090)
        assert session.queue_depth() == 0 and session.stats["requests"] == 0  # nothing was queued
    finally:
        session.close()
    assert {k: server.session.stats[k] for k in ("requests", "batches")} == {k: before[k] for k in ("requests", "batches")}
    assert ask(client, img, max_tokens=2).choices  # and the server answers the next one


# --- structured outputs -------------------------------------------------------------------------------------------
ACTION = {"type": "object", "properties": {"action": {"enum": ["stay", "forward", "left", "right"]}},
          "required": ["action"], "additionalProperties": False}


def test_response_format_json_schema_is_schema_valid_and_equals_run(client, tmp_path, capsys):
    import jsonschema

    img = random_image(4, (96, 64))
    (tmp_path / "f.png").write_bytes(png(img))
    (tmp_path / "s.json").write_text(json.dumps(ACTION))
    for mode in ("loop", "baseline", "adaptive"):
        assert main(["run", "--model", MODEL, "--image", str(tmp_path / "f.png"), "--prompt", PROMPT, "--mode", mode,
                     "--max-new-tokens", "32", "--json-schema", str(tmp_path / "s.json"), "--json"]) == 0
        ref = json.loads(capsys.readouterr().out)
        r = ask(client, img, max_tokens=32, extra_body={"edgevr": {"mode": mode}},
                response_format={"type": "json_schema", "json_schema": {"name": "step", "schema": ACTION,
                                                                        "strict": True}})
        text = r.choices[0].message.content
        jsonschema.validate(json.loads(text), ACTION)
        assert r.choices[0].finish_reason == "stop" == ref["finish_reason"]
        assert text == ref["answer"] and r.model_extra["edgevr"]["tokens"] == ref["tokens"]


def test_structured_outputs_like_vllm_and_json_object(client, tmp_path, capsys):
    img = random_image(5, (96, 64))
    (tmp_path / "f.png").write_bytes(png(img))
    for body, flags, ok in [({"choice": ["yes", "no"]}, ["--choice", "yes,no"], lambda t: t in ("yes", "no")),
                            ({"regex": "[0-9]{2}"}, ["--regex", "[0-9]{2}"], lambda t: re.fullmatch("[0-9]{2}", t)),
                            ({"json": ACTION}, None, lambda t: json.loads(t)["action"] in ACTION["properties"]
                             ["action"]["enum"])]:
        r = ask(client, img, max_tokens=32, extra_body={"structured_outputs": body})
        assert ok(r.choices[0].message.content) and r.choices[0].finish_reason == "stop"
        if flags:
            assert main(["run", "--model", MODEL, "--image", str(tmp_path / "f.png"), "--prompt", PROMPT,
                         "--max-new-tokens", "32", *flags, "--json"]) == 0
            assert json.loads(capsys.readouterr().out)["tokens"] == r.model_extra["edgevr"]["tokens"]
    r = ask(client, img, max_tokens=64, response_format={"type": "json_object"})
    assert r.choices[0].message.content.startswith("{")
    if r.choices[0].finish_reason == "stop":
        assert isinstance(json.loads(r.choices[0].message.content), dict)
    chunks = list(ask(client, img, max_tokens=32, stream=True, extra_body={"structured_outputs": {"json": ACTION}}))
    streamed = "".join(c.choices[0].delta.content or "" for c in chunks if c.choices)
    assert json.loads(streamed)["action"] in ACTION["properties"]["action"]["enum"]


def test_bad_constraints_are_400(client):
    msgs = user(data_url(random_image(0)))
    for kw, needle in [
        (dict(response_format={"type": "json_schema", "json_schema": {"name": "x", "schema": {"type": "objekt"}}}),
         "invalid json_schema"),
        (dict(response_format={"type": "json_schema", "json_schema": {"schema": ACTION}}), "needs 'json_schema'"),
        (dict(response_format={"type": "yaml"}), "'response_format' must be"),
        (dict(extra_body={"structured_outputs": {"regex": "a("}}), "invalid regex"),
        (dict(extra_body={"structured_outputs": {"regex": "a", "choice": ["a"]}}), "exactly one of"),
        (dict(extra_body={"structured_outputs": {"choice": []}}), "non-empty list"),
        (dict(extra_body={"structured_outputs": {"ebnf": "x"}}), "unknown: ebnf"),
        (dict(response_format={"type": "json_object"}, extra_body={"structured_outputs": {"regex": "a"}}),
         "not both"),
    ]:
        message = _bad(client, messages=msgs, **kw)
        assert needle in message and "\n" not in message


def test_the_shipped_model_served_with_a_json_schema_answers_schema_valid_json(tmp_path):
    """response_format json_schema through the official openai client on the shipped mini-social model (its own
    trained weights, the loop), for the navigation action and a schema of its own."""
    pytest.importorskip("llguidance")
    import jsonschema

    from edgevr.engine import EngineSpec, open_engine

    eng = open_engine(EngineSpec(model="mini-social"))
    session = Session(eng, model_id="mini-social", warmup=False)
    scene = {"type": "object", "properties": {"people": {"type": "integer", "minimum": 0, "maximum": 9},
                                              "robot_lights": {"enum": ["blue", "orange", "green", "pink"]}},
             "required": ["people", "robot_lights"], "additionalProperties": False}
    from PIL import Image

    img = Image.open(ROOT / "examples" / "scene.png")
    with serving(session, ServeConfig(Limits())) as srv:
        c = srv.client
        for schema in (ACTION, scene):
            r = c.chat.completions.create(model="mini-social", max_tokens=48, messages=user(
                data_url(img), "Describe the scene as JSON."), response_format={
                "type": "json_schema", "json_schema": {"name": "answer", "schema": schema, "strict": True}})
            assert r.choices[0].finish_reason == "stop"
            jsonschema.validate(json.loads(r.choices[0].message.content), schema)
