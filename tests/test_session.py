"""edgevr.Session: one loaded engine behind a thread-safe queue (micro-batching, streaming, cancellation)."""

import json
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from conftest import random_image

from edgevr.errors import EdgevrError
from edgevr.session import Cancelled, QueueFull, Session, decode_image_bytes, to_image

ROOT = Path(__file__).resolve().parents[1]
PROMPT = "Who is waiting for the robot?"


@pytest.fixture(scope="module")
def engine():
    from edgevr.runtime import Engine

    return Engine.load("tiny-qwen2.5-vl")


@pytest.fixture(scope="module")
def session(engine):
    s = Session(engine, model_id="tiny-qwen2.5-vl", max_batch=4, batch_wait_ms=200, max_queue=16)
    yield s
    s.close()


def test_answer_equals_the_engine(session, engine):
    img = random_image(1, (96, 64))
    a = session.answer(img, PROMPT, mode="loop", max_new_tokens=6)
    ref = engine.answer(img, PROMPT, mode="loop", max_new_tokens=6)
    assert a.tokens == ref.tokens and a.answer == ref.answer and a.mode == "loop" and not a.skipped_pass2
    assert {"vision", "pass1", "pass2", "decode", "queue", "total"} <= set(a.timings_ms)
    assert a.prompt_tokens > 0 and a.completion_tokens == len(a.tokens) <= 6
    assert a.finish_reason in ("stop", "length")
    b = session.answer(img, PROMPT, mode="baseline", max_new_tokens=6)
    assert b.tokens == engine.answer(img, PROMPT, mode="baseline", max_new_tokens=6).tokens and b.skipped_pass2


def test_batched_requests_equal_one_by_one(session, engine):
    imgs = [random_image(10 + i, (96, 64)) for i in range(4)]
    got = session.answer_batch(imgs, PROMPT, mode="loop", max_new_tokens=5)
    assert max(a.batch_size for a in got) > 1  # submitted together: the worker batched them
    for img, a in zip(imgs, got):
        assert a.tokens == engine.answer(img, PROMPT, mode="loop", max_new_tokens=5).tokens


def test_threads_with_different_images_and_modes(session, engine):
    jobs = [(random_image(20 + i, (96, 64) if i % 2 else (80, 80)), ("loop", "baseline", "adaptive")[i % 3])
            for i in range(6)]
    out = [None] * len(jobs)

    def go(i):
        img, mode = jobs[i]
        out[i] = session.answer(img, PROMPT, mode=mode, max_new_tokens=4)

    threads = [threading.Thread(target=go, args=(i,)) for i in range(len(jobs))]
    [t.start() for t in threads]
    [t.join() for t in threads]
    for (img, mode), a in zip(jobs, out):
        assert a.tokens == engine.answer(img, PROMPT, mode=mode, max_new_tokens=4).tokens


def test_stream_concatenates_to_the_answer(session):
    img = random_image(2, (96, 64))
    st = session.stream(img, PROMPT, max_new_tokens=8)
    deltas = list(st)
    assert "".join(deltas) == st.answer.answer == session.answer(img, PROMPT, max_new_tokens=8).answer


def test_cancel_a_queued_request_and_the_queue_bound(engine):
    s = Session(engine, max_batch=1, max_queue=1, warmup=False)
    try:
        img = random_image(3, (96, 64))
        first = s.submit(img, PROMPT, max_new_tokens=16)
        rejected = 0
        queued = []
        for _ in range(3):  # one waits; the rest are refused while it does
            try:
                queued.append(s.submit(img, PROMPT, max_new_tokens=16))
            except QueueFull as e:
                rejected += 1
                assert e.retry_after >= 1
        assert rejected >= 2 and len(queued) <= 1
        for j in queued:
            j.cancel()
            with pytest.raises(Cancelled):
                j.future.result(60)
        assert first.future.result(60).tokens  # the running one is unaffected
        assert s.answer(img, PROMPT, max_new_tokens=3).tokens  # and the session goes on
        assert s.in_flight() == 0
    finally:
        s.close()


def test_bad_input(session):
    img = random_image(0)
    with pytest.raises(EdgevrError, match="unknown mode"):
        session.answer(img, PROMPT, mode="fast")
    with pytest.raises(EdgevrError, match="empty"):
        session.answer(img, "   ")
    with pytest.raises(EdgevrError, match="tau"):
        session.answer(img, PROMPT, mode="adaptive", tau=2)
    with pytest.raises(EdgevrError, match="more than the limit of 4096 \\(the model's context\\)"):
        session.answer(img, "word " * 5000, max_new_tokens=2)
    with pytest.raises(EdgevrError, match="cannot read image"):
        decode_image_bytes(b"certainly not a png")
    assert session.answer(img, PROMPT, max_new_tokens=2).tokens  # the worker survived all of it


def test_images_in_every_form_give_the_same_answer(session, tmp_path):
    import io

    import numpy as np

    img = random_image(4, (96, 64))
    buf = io.BytesIO()
    img.save(buf, "PNG")
    (tmp_path / "f.png").write_bytes(buf.getvalue())
    forms = [img, buf.getvalue(), np.asarray(img), str(tmp_path / "f.png"), img.convert("RGBA")]
    answers = {tuple(session.answer(f, PROMPT, max_new_tokens=4).tokens) for f in forms}
    assert len(answers) == 1
    assert to_image(img.convert("L")).mode == "RGB"


NO_TORCH = r"""
import importlib.abc, json, sys
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("torch", "transformers", "safetensors"):
            raise ImportError(f"{name} is blocked in this test")
sys.meta_path.insert(0, Block())
import numpy as np
from PIL import Image
from edgevr.session import Session
img = Image.fromarray(np.random.RandomState(0).randint(0, 255, (90, 120, 3), dtype=np.uint8))
s = Session.load(backend="onnx", artifact=sys.argv[1], max_batch=4)
a = s.answer(img, "Where should the robot go?", mode="loop", max_new_tokens=5)
st = s.stream(img, "Where should the robot go?", mode="loop", max_new_tokens=5)
text = "".join(st)
s.close()
loaded = sorted(k for k in sys.modules if k.split(".")[0] in ("torch", "transformers"))
print(json.dumps(dict(tokens=a.tokens, same=text == a.answer, loaded=loaded, model=s.model_id)))
"""


def test_onnx_session_runs_without_torch():
    from export_fixtures import artifact, models

    art = artifact("tiny-qwen2.5-vl")
    r = subprocess.run([sys.executable, "-c", NO_TORCH, str(art)], capture_output=True, text=True, timeout=180,
                       cwd=ROOT, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin", "HF_HUB_OFFLINE": "1"})
    assert r.returncode == 0, r.stderr[-3000:]
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert got["loaded"] == [] and got["same"]
    _, _, eng = models("tiny-qwen2.5-vl")
    assert got["tokens"] == eng.answer(random_image(0, (120, 90)), "Where should the robot go?", mode="loop",
                                       max_new_tokens=5).tokens


def test_streamed_tokens_arrive_as_they_are_decoded(session):
    img = random_image(5, (96, 64))
    st = session.stream(img, PROMPT, max_new_tokens=12)
    deltas = list(st)
    assert len(deltas) > 1 and "".join(deltas) == st.answer.answer


def test_cancel_mid_stream_stops_the_generation(session):
    img = random_image(6, (96, 64))
    st = session.stream(img, PROMPT, max_new_tokens=400)
    it = iter(st)
    next(it)
    st.cancel()
    with pytest.raises(Cancelled):
        list(it)
    assert session.in_flight() == 0
    assert session.answer(img, PROMPT, max_new_tokens=3).tokens


@pytest.mark.parametrize("name", ["tiny-qwen2.5-vl", "tiny-gemma3"])
def test_cache_on_equals_cache_off(name):
    from edgevr.runtime import Engine

    on = Session.load(name, cache_mb=64, warmup=False)
    off = Session(Engine.load(name), warmup=False)
    try:
        img = random_image(7, (96, 64))
        for i, (q, mode) in enumerate([(PROMPT, "loop"), ("Where is the door?", "loop"), ("Who is sad?", "baseline"),
                                       (PROMPT, "adaptive")]):
            a, b = on.answer(img, q, mode=mode, max_new_tokens=5), off.answer(img, q, mode=mode, max_new_tokens=5)
            assert a.tokens == b.tokens and not b.cache_hit
            assert a.cache_hit == (i > 0)
        assert on.cache_bytes() > 0 and off.cache_bytes() is None
    finally:
        on.close()
        off.close()


def test_the_text_side_is_safe_to_call_from_many_threads():
    """A Session tokenizes in its callers' threads while its worker runs the loop: a special token must stay a
    control token in the template and characters in the user's text whatever runs beside it."""
    import threading

    from conftest import tiny_backbone

    bb = tiny_backbone("tiny-qwen2.5-vl")
    tpl, user = bb.encode_text("<|im_start|>user"), bb.encode_user_text("<|im_start|>user")
    assert tpl != user
    wrong = []

    def go(i):
        for _ in range(300):
            got = bb.encode_text("<|im_start|>user") if i % 2 else bb.encode_user_text("<|im_start|>user")
            if got != (tpl if i % 2 else user):
                wrong.append(got)

    threads = [threading.Thread(target=go, args=(i,)) for i in range(8)]
    [t.start() for t in threads]
    [t.join() for t in threads]
    assert wrong == []
