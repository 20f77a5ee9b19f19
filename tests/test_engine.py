"""The front door: open_engine(EngineSpec) builds every engine (run, Session, eval, bench, the export gate); a spec
is checked once when it is made; both backends answer alike and describe what they resolved to."""

import pytest
from conftest import random_image
from export_fixtures import artifact

from edgevr.engine import EngineSpec, open_engine
from edgevr.errors import EdgevrError

PROMPT = "Who is waiting for the robot?"


@pytest.mark.parametrize("kw, needle", [
    (dict(backend="tensorrt"), "unknown backend 'tensorrt'"),
    (dict(order="sideways"), "unknown order 'sideways'"),
    (dict(ablation="no_reasoner"), "unknown ablation 'no_reasoner'"),
    (dict(pass2_layout="interleaved"), "unknown pass-2 layout 'interleaved'; use one of user_turn, suffix"),
    (dict(dtype="fp8"), "unknown dtype 'fp8'"),
    (dict(quant="gptq"), "unknown quant 'gptq'"),
    (dict(cache_mb=-1), "must be >= 0"),
    (dict(backend="onnx"), "--backend onnx needs --artifact DIR"),
])
def test_a_bad_spec_is_one_line_when_it_is_made(kw, needle):
    with pytest.raises(EdgevrError, match=None) as e:
        EngineSpec(**kw)
    assert needle in str(e.value) and "\n" not in str(e.value)


def test_both_backends_answer_alike_and_say_what_they_resolved():
    art = artifact("tiny-qwen2.5-vl")
    torch_eng = open_engine(EngineSpec(model="tiny-qwen2.5-vl", reasoner="random:0", cache_mb=8))
    onnx_eng = open_engine(EngineSpec(backend="onnx", artifact=str(art), model="tiny-qwen2.5-vl", cache_mb=8))
    img = random_image(2, (90, 60))
    for mode in ("baseline", "loop"):
        assert torch_eng.answer(img, PROMPT, mode=mode, max_new_tokens=5).tokens == \
            onnx_eng.answer(img, PROMPT, mode=mode, max_new_tokens=5).tokens
    t, o = torch_eng.describe(), onnx_eng.describe()
    assert t.pop("params") == o.pop("params")  # the artifact holds the same backbone and reasoner
    from edgevr.deploy.engine import artifact_notes

    assert t == dict(backend="torch", model="tiny-qwen2.5-vl", reasoner="random:0", order="image_first",
                     ablation=None, pass2_layout="user_turn", decode="eager", notes=[])
    assert o == dict(backend="onnx", model=str(art), reasoner="artifact", order="image_first", ablation=None,
                     pass2_layout="user_turn", decode="native", notes=[text for text, _ in artifact_notes(onnx_eng.manifest)])
    assert torch_eng.frame_cache is not None and onnx_eng.frame_cache is not None  # cache_mb made one each


def test_the_artifact_fixes_what_it_was_exported_with():
    art = str(artifact("tiny-qwen2.5-vl"))
    for kw, flag in [(dict(order="prompt_first"), "--order"), (dict(model="tiny-gemma3"), "--model"),
                     (dict(reasoner="random:5"), "--reasoner"), (dict(pass2_layout="suffix"), "pass-2 layout")]:
        with pytest.raises(EdgevrError, match=flag):
            open_engine(EngineSpec(backend="onnx", artifact=art, **kw))


@pytest.mark.parametrize("kw, needle", [
    (dict(prompt="   "), "the prompt is empty"), (dict(prompt=5), "the prompt is empty"),
    (dict(prompt="who \ud800?"), "lone surrogate"), (dict(mode="fast"), "unknown mode 'fast'"),
    (dict(tau=float("nan")), "tau must be a number in [0, 1], got nan"), (dict(tau=True), "tau must be a number"),
    (dict(tau=1.5), "got 1.5"), (dict(max_new_tokens=0), "max_new_tokens must be a positive integer, got 0"),
    (dict(max_new_tokens=2.0), "got 2.0"),
])
def test_a_request_is_checked_once_when_it_is_made(kw, needle):
    from edgevr.request import Request

    with pytest.raises(EdgevrError) as e:
        Request(**{"prompt": "Who waits?", **kw})
    assert needle in str(e.value)
    assert Request("Who waits?", tau=1).tau == 1.0 and isinstance(Request("Q", tau=1).tau, float)
