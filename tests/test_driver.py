"""The one loop driver: reentrant across threads, the frame cache is exact, tokens stream as they are decoded
and generation stops when asked — on the torch backend and (one backbone) the onnx backend."""

import threading

import pytest
from conftest import TINY, lora_backbone, random_image, tiny_backbone

from edgevr.errors import EdgevrError
from edgevr.framecache import FrameCache, image_digest
from edgevr.reasoner import resolve_reasoner
from edgevr.runtime import Engine
from edgevr.sequence import ORDERS

QUESTIONS = ["Who wants help?", "Is the path clear?", "What is the person on the left doing?"]


def _engine(name, order="image_first", cache_mb=0, **kw):
    bb = tiny_backbone(name)
    return Engine(bb, resolve_reasoner("random:1", bb), order=order, keep_logits=True,
                  frame_cache=FrameCache.from_mb(cache_mb), **kw)


def test_threads_on_one_engine_each_get_their_single_thread_tokens():
    eng = _engine("tiny-qwen2.5-vl")
    imgs = [random_image(s, size=(80 + 20 * s, 60 + 10 * s)) for s in range(4)]
    alone = [eng.answer(im, QUESTIONS[i % 3], max_new_tokens=6).tokens for i, im in enumerate(imgs)]
    got = [None] * len(imgs)

    def work(i):
        for _ in range(3):
            got[i] = eng.answer(imgs[i], QUESTIONS[i % 3], max_new_tokens=6).tokens
            assert got[i] == alone[i]

    threads = [threading.Thread(target=work, args=(i,)) for i in range(len(imgs))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert got == alone


@pytest.mark.parametrize("name", TINY)
@pytest.mark.parametrize("order", ORDERS)
def test_frame_cache_gives_the_tokens_of_no_cache(name, order):
    plain, cached = _engine(name, order), _engine(name, order, cache_mb=64)
    img = random_image(3)
    for i, q in enumerate(QUESTIONS):
        a, b = plain.answer(img, q, max_new_tokens=6), cached.answer(img, q, max_new_tokens=6)
        assert a.tokens == b.tokens
        assert all((x - y).abs().max() <= 1e-4 for x, y in zip(a.logits, b.logits))
        assert b.cache_hit == (i > 0) and not a.cache_hit
    st = cached.frame_cache.stats()
    assert st["hits"] > 0 and 0 < st["bytes"] <= st["max_bytes"]
    if order == "image_first":  # pass 1's prefix (KV, z, the re-encoded image) is reused as well
        assert any(k[0] == "prefix" for k in cached.frame_cache._items)
    else:  # the states at the image tokens depend on the question: only the encoding is reused
        assert not any(k[0] == "prefix" for k in cached.frame_cache._items)


def test_frame_cache_is_bounded_and_evicts_least_recently_used():
    eng = _engine("tiny-qwen2.5-vl", cache_mb=64)
    eng.answer(random_image(0), QUESTIONS[0], max_new_tokens=2)
    one_frame = eng.frame_cache.bytes
    small = _engine("tiny-qwen2.5-vl", cache_mb=1.5 * one_frame / 2 ** 20)
    for s in range(3):
        small.answer(random_image(s), QUESTIONS[0], max_new_tokens=2)
    st = small.frame_cache.stats()
    assert st["bytes"] <= st["max_bytes"] and st["evictions"] > 0
    assert small.answer(random_image(2), QUESTIONS[1], max_new_tokens=2).cache_hit  # the newest frame stayed


def test_cache_entries_are_sized_by_the_backend_and_never_left_pinned():
    eng = _engine("tiny-qwen2.5-vl", cache_mb=64)
    eng.answer(random_image(0), QUESTIONS[0], max_new_tokens=2)
    cache, be = eng.frame_cache, eng.driver.be
    kinds = sorted(type(v).__name__ for v, _ in cache._items.values())
    assert kinds == ["FrameEntry", "PrefixEntry"]
    assert cache.bytes == sum(v.nbytes(be.nbytes) for v, _ in cache._items.values()) > 0
    prefix = next(v for v, _ in cache._items.values() if type(v).__name__ == "PrefixEntry")
    assert prefix.reencoded is not None  # the re-encoding made on first use is counted in its commit
    assert cache.stats()["pinned"] == 0
    with pytest.raises(EdgevrError, match="context"):  # a request refused after preprocessing keeps nothing
        eng.answer(random_image(5), QUESTIONS[0] * 400, max_new_tokens=2)
    assert cache.stats()["pinned"] == 0 and len(cache) == 2


def test_an_entry_in_use_is_not_evicted():
    cache = FrameCache(100)
    entry, hit = cache.checkout("a", dict)
    assert not hit
    cache.commit("a", entry, 60)
    held, hit = cache.checkout("a", dict)  # a request holds "a" ...
    assert hit and held is entry
    b, _ = cache.checkout("b", dict)
    cache.commit("b", b, 60)  # ... so the over-full cache evicts the newer, unpinned "b", not "a"
    assert list(cache._items) == ["a"] and cache.bytes == 60 and cache.evictions == 1
    cache.commit("a", held, 60)  # released
    c, _ = cache.checkout("c", dict)
    cache.commit("c", c, 60)  # now "a" is the least recently used unpinned entry
    assert list(cache._items) == ["c"] and cache.evictions == 2
    cache.checkout("d", dict)
    cache.release("d")  # a failed request's miss is not stored
    assert list(cache._items) == ["c"] and cache.stats()["pinned"] == 0


def test_image_digest_is_content_not_identity():
    a, b = random_image(0), random_image(0)
    assert image_digest(a) == image_digest(b) != image_digest(random_image(1))
    assert image_digest(a) != image_digest(a.convert("L").convert("RGB"))


def test_tokens_stream_in_order_and_generation_stops_when_asked():
    eng = _engine("tiny-gemma3")
    img = random_image(2)
    full = eng.answer(img, QUESTIONS[0], max_new_tokens=8).tokens
    seen = []
    streamed = eng.answer(img, QUESTIONS[0], max_new_tokens=8, on_token=lambda b, t: seen.append((b, t)))
    assert [t for _, t in seen] == streamed.tokens == full and {b for b, _ in seen} == {0}
    short = eng.answer(img, QUESTIONS[0], max_new_tokens=8, should_stop=lambda: len(seen) >= 11,
                       on_token=lambda b, t: seen.append((b, t)))
    assert short.tokens == full[:3]


def test_batch_streams_each_sample_under_its_index():
    eng = _engine("tiny-llava-ov-1.5")
    imgs = [random_image(s) for s in range(2)]
    seen = {0: [], 1: []}
    res = eng.answer_batch(imgs, QUESTIONS[:2], max_new_tokens=5, on_token=lambda b, t: seen[b].append(t))
    assert [seen[0], seen[1]] == [r.tokens for r in res]


def test_lora_engine_with_frame_cache_still_equals_naive():
    bb = lora_backbone("tiny-qwen2.5-vl")
    eng = Engine(bb, resolve_reasoner("random:4", bb), keep_logits=True, frame_cache=FrameCache.from_mb(64))
    img = random_image(8)
    for q in QUESTIONS[:2]:
        assert eng.answer(img, q, "loop", max_new_tokens=4).tokens == eng.answer(img, q, "naive", max_new_tokens=4).tokens


def test_driver_records_one_decode_span_per_step():
    eng = _engine("tiny-qwen2.5-vl")
    res = eng.answer(random_image(0), QUESTIONS[0], max_new_tokens=5)
    decode = [s for s in res.spans if s[0] == "decode"]
    assert len(decode) == len(res.tokens) - 1
    names = [s[0] for s in res.spans]
    assert names.index("vision") < names.index("pass1") < names.index("reasoner+reencode") < names.index("pass2")
    assert all(a[2] <= b[1] + 1e-6 for a, b in zip(res.spans, res.spans[1:]))  # in order, not overlapping


def _spy(be) -> list:
    """Records the name of every model call the backend makes (pass 1 / pass 2 prefills, re-encodes, decode steps)."""
    calls = []
    for name in ("prefill", "reencode", "step"):
        real = getattr(be, name)
        setattr(be, name, lambda *a, real=real, name=name, **k: (calls.append(name), real(*a, **k))[1])
    return calls


def _torch_engine():
    return _engine("tiny-qwen2.5-vl")


def _onnx_engine():
    from export_fixtures import artifact

    from edgevr.engine import EngineSpec, open_engine

    return open_engine(EngineSpec(backend="onnx", artifact=str(artifact("tiny-qwen2.5-vl")), device="cpu"))


@pytest.mark.parametrize("make", [_torch_engine, _onnx_engine], ids=["torch", "onnx"])
def test_a_stop_is_seen_at_the_next_boundary_and_no_model_call_follows_it(make):
    """should_stop is asked after pass 1, after the re-encode and before every decode step; once it says stop, the
    engine makes no further model call (it is free within one step), and the tokens so far are the full answer's."""
    eng = make()
    img = random_image(5, (96, 64))
    calls = _spy(eng.driver.be)
    full = eng.answer(img, QUESTIONS[1], max_new_tokens=6, should_stop=lambda: False).tokens
    whole = list(calls)
    assert whole.count("reencode") == 1 and whole.count("step") == len(full) - 1 and len(full) >= 3
    for k in range(1, 3 + len(full) - 1):
        calls.clear()
        asked, at_stop = [], []

        def stop():
            asked.append(len(calls))
            if len(asked) == k:
                at_stop.append(len(calls))
            return len(asked) >= k

        r = eng.answer(img, QUESTIONS[1], max_new_tokens=6, should_stop=stop)
        assert len(asked) == k and calls == whole[:at_stop[0]]  # nothing ran after the stop was seen
        if k == 1:  # after pass 1: no re-encode, no pass 2, no token
            assert "reencode" not in calls and r.tokens == []
        elif k == 2:  # after the re-encode: no pass 2 prefill
            assert calls[-1] == "reencode" and r.tokens == []
        else:  # before decode step k - 2: the tokens of the steps that ran
            assert calls.count("step") == k - 3 and r.tokens == full[:k - 2]


def _shared(bb, cache, **kw):
    from edgevr.engine import EngineSpec, open_engine

    return open_engine(EngineSpec(model="tiny-qwen2.5-vl", **kw), bb=bb, frame_cache=cache)


def test_two_reasoners_on_one_frame_never_share_pass1_work():
    """Two engines on one backbone and one frame cache, as in a server with two --reasoner NAME=DIR: each answer
    equals that reasoner's answer without a cache; the frame's encoding is shared, pass 1's prefix is not."""
    bb, cache = tiny_backbone("tiny-qwen2.5-vl"), FrameCache.from_mb(64)
    img, q = random_image(7, (96, 64)), QUESTIONS[0]
    engines = {r: _shared(bb, cache, reasoner=r) for r in ("random:1", "random:2")}
    alone = {r: _shared(bb, None, reasoner=r).answer(img, q, max_new_tokens=8).tokens for r in engines}
    assert alone["random:1"] != alone["random:2"]  # sharing the re-encoded image would make them equal
    for r, eng in engines.items():
        assert eng.answer(img, q, max_new_tokens=8).tokens == alone[r]
    assert cache.stats()["entries"] == 3  # one frame entry, one pass-1 prefix per reasoner
    for r, eng in engines.items():  # and each reuses its own
        again = eng.answer(img, QUESTIONS[1], max_new_tokens=8)
        assert again.cache_hit and again.tokens == _shared(bb, None, reasoner=r).answer(
            img, QUESTIONS[1], max_new_tokens=8).tokens


@pytest.mark.parametrize("settings", [dict(ablation="no_mlp"), dict(pass2_layout="suffix")], ids=["ablation", "layout"])
def test_settings_that_change_the_encoding_keep_their_own_cache_entries(settings):
    bb, cache = tiny_backbone("tiny-qwen2.5-vl"), FrameCache.from_mb(64)
    img, q = random_image(8, (96, 64)), QUESTIONS[2]
    plain, other = _shared(bb, cache, reasoner="random:1"), _shared(bb, cache, reasoner="random:1", **settings)
    want = _shared(bb, None, reasoner="random:1", **settings).answer(img, q, max_new_tokens=8).tokens
    plain.answer(img, q, max_new_tokens=8)
    assert other.answer(img, q, max_new_tokens=8).tokens == want
