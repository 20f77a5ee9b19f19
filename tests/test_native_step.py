"""EngineSpec(decode="native"): the decode step as one call of the hand-fused CPU kernel (edgevr.nativestep,
csrc/decode_cpu.cpp). It answers what the eager step answers (same greedy tokens, logits within 1e-4) on every
backbone and mode, through padded batches, reallocating caches, the frame cache's forks and Gemma 3's sliding
window; against fp64 its error is at most twice PyTorch's own fp32 error; what it cannot run it refuses in one
line and the engine decodes eagerly; its host API refuses bad arguments with a ValueError, never a crash."""

import copy
import logging

import numpy as np
import pytest
import torch
from conftest import TINY, random_image

from edgevr import nativestep
from edgevr.driver import Seq
from edgevr.engine import EngineSpec, open_engine
from edgevr.errors import EdgevrError
from edgevr.kernels_np import _C

torch.set_num_threads(2)
MODES = ["baseline", "loop", "adaptive"]


@pytest.fixture(scope="module", params=TINY)
def engines(request):
    """(eager, native) engines of one tiny backbone, on the same weights."""
    eager = open_engine(EngineSpec(model=request.param, keep_logits=True))
    fast = open_engine(EngineSpec(model=request.param, keep_logits=True, decode="native"), bb=eager.bb,
                       reasoner=eager.reasoner)
    return eager, fast


def same_answers(eager, fast, images, prompts, mode, **kw):
    want = eager.answer_batch(images, prompts, mode, max_new_tokens=12, **kw)
    calls = fast.backend.fast.calls
    got = fast.answer_batch(images, prompts, mode, max_new_tokens=12, **kw)
    assert fast.backend.fast.calls > calls, "the native step did not run"
    for w, g in zip(want, got):
        assert g.tokens == w.tokens
        assert len(g.logits) == len(w.logits)
        for a, b in zip(w.logits, g.logits):
            np.testing.assert_allclose(np.asarray(b), np.asarray(a), atol=1e-4, rtol=0)


@pytest.mark.parametrize("mode", MODES)
def test_native_step_answers_as_the_eager_step(engines, mode):
    eager, fast = engines
    same_answers(eager, fast, [random_image(1)], ["What is in the picture?"], mode)
    assert fast.backend.fast.failed is None and fast.describe()["notes"] == []
    assert fast.describe()["decode"] == "native"


def test_padded_batches_and_reallocation(engines):
    """Left-padded rows of different lengths, and a forced decode past the cache's headroom (it reallocates);
    on Gemma 3 the 100 forced tokens also run far past its 16-token sliding window."""
    eager, fast = engines
    same_answers(eager, fast, [random_image(4), random_image(5)], ["Short?", "A longer second question here?"],
                 "loop")
    same_answers(eager, fast, [random_image(3)], ["A much longer question about the colours of this picture?"],
                 "loop", force_tokens=list(range(40, 140)))


def test_frame_cache_forks_stay_exact(engines):
    eager, fast = engines
    cached = open_engine(EngineSpec(model=fast.bb.name, keep_logits=True, decode="native", cache_mb=64),
                         bb=fast.bb, reasoner=fast.reasoner)
    img = random_image(6)
    for prompt in ["What is it?", "What is it?", "Where is it?"]:  # a miss, a hit, a hit on the image only
        same_answers(eager, cached, [img], [prompt], "loop")


def _text_seq(bb, ids: np.ndarray) -> Seq:
    mask = np.ones_like(ids)
    pos = bb.positions(ids, mask, [])
    return Seq(ids, mask, pos, ids.shape[1])


@pytest.mark.parametrize("model", TINY)
def test_error_against_fp64_is_at_most_twice_pytorchs(model):
    """One decode step after a 40-token text prefix: |native - fp64| <= 2 |eager fp32 - fp64| (max over the
    logits of 4 tokens), fp64 being transformers' own forward over the whole sequence, without a cache."""
    eng = open_engine(EngineSpec(model=model, decode="native"))
    be, bb = eng.backend, eng.bb
    bb64 = copy.copy(bb)
    bb64.model = copy.deepcopy(bb.model).double()
    rng = np.random.default_rng(0)
    err_native, err_torch = 0.0, 0.0
    for tok in rng.integers(3, 250, size=4):
        ids = rng.integers(3, 250, size=(1, 41))
        ids[0, -1] = tok
        seq = _text_seq(bb, ids)
        pre = Seq(ids[:, :-1], seq.mask[:, :-1], seq.positions[..., :-1], 40)
        outs = []
        for step in (be.fast, be.eager_step):
            _, _, cache = be.prefill(pre, 0, 40, None, be.new_cache())
            logits, _ = step(seq, [int(tok)], cache)
            outs.append(logits.double())
        with torch.no_grad():
            x = bb64.embed(torch.from_numpy(ids), None)
            hidden, _ = bb64.llm(x, torch.from_numpy(seq.positions), None)
            ref = bb64.logits(hidden[:, -1])
        err_native = max(err_native, float((outs[0] - ref).abs().max()))
        err_torch = max(err_torch, float((outs[1] - ref).abs().max()))
    assert be.fast.failed is None
    assert err_native <= 2 * err_torch, (err_native, err_torch)


def test_default_is_eager_and_onnx_refuses_it():
    assert EngineSpec().decode == "eager"
    with pytest.raises(EdgevrError, match="--decode native"):
        open_engine(EngineSpec(backend="onnx", artifact="no-such-artifact", decode="native"))


def _warned(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if "--decode native is off" in r.getMessage()]


def test_what_it_cannot_run_it_refuses_in_one_line(caplog):
    """A bf16 LLM is refused when the engine is made: one line, then eager answers (the same as an eager engine's)."""
    eager = open_engine(EngineSpec(model="tiny-qwen2.5-vl", dtype="bf16"))
    with caplog.at_level(logging.WARNING, logger="edgevr"):
        fast = open_engine(EngineSpec(model="tiny-qwen2.5-vl", dtype="bf16", decode="native"), bb=eager.bb,
                           reasoner=eager.reasoner)
    lines = _warned(caplog)
    assert len(lines) == 1 and "fp32 on CPU" in lines[0] and "eagerly" in lines[0]
    assert fast.describe()["notes"] == [f"--decode native is off: {fast.backend.fast.failed}"]
    img, prompt = [random_image(8)], ["What is it?"]
    assert fast.answer_batch(img, prompt, "loop", max_new_tokens=8)[0].tokens == \
        eager.answer_batch(img, prompt, "loop", max_new_tokens=8)[0].tokens


@pytest.mark.parametrize("name", ["tiny-qwen2.5-vl", "tiny-gemma3"])
def test_lora_backbones_decode_on_the_base_weights(name):
    """LoRA is on in pass 1 only: the native step decodes on the base weights, as the eager step does with the
    adapters off (random non-zero adapters, so pass 1 differs)."""
    from conftest import lora_backbone

    bb = lora_backbone(name)
    eager = open_engine(EngineSpec(model=name, reasoner="random:4", keep_logits=True), bb=bb)
    fast = open_engine(EngineSpec(model=name, reasoner="random:4", keep_logits=True, decode="native"), bb=bb,
                       reasoner=eager.reasoner)
    assert fast.backend.fast.failed is None
    same_answers(eager, fast, [random_image(9)], ["What is in the picture?"], "loop")
    assert "pass1_no_lora" in fast.answer(random_image(9), "Who?", "loop", max_new_tokens=2).timings_ms


def test_quantised_and_odd_linears_are_refused():
    eng = open_engine(EngineSpec(model="tiny-qwen2.5-vl"))
    bb = copy.copy(eng.bb)
    bb.model = copy.deepcopy(eng.bb.model)
    bb.model.model.language_model.layers[1].mlp.up_proj = torch.nn.Sequential(
        bb.model.model.language_model.layers[1].mlp.up_proj)
    with pytest.raises(nativestep.Unsupported, match="layer 1 u_proj is a Sequential, not a torch Linear"):
        nativestep.NativeModel(bb)
    bb.model = copy.deepcopy(eng.bb.model)
    bb.model.model.language_model.layers[0].mlp.down_proj.bias = torch.nn.Parameter(torch.zeros(bb.llm_width))
    with pytest.raises(nativestep.Unsupported, match="layer 0 d_proj has a bias"):
        nativestep.NativeModel(bb)


def test_a_step_that_differs_turns_itself_off_in_one_line(engines, monkeypatch, caplog):
    eager, fast = engines
    broken = open_engine(EngineSpec(model=fast.bb.name, keep_logits=True, decode="native"), bb=fast.bb,
                         reasoner=fast.reasoner)
    monkeypatch.setattr(nativestep, "TOLERANCE", -1.0)  # every difference is too big
    img, prompt = [random_image(7)], ["What is it?"]
    with caplog.at_level(logging.WARNING, logger="edgevr"):
        got = broken.answer_batch(img, prompt, "loop", max_new_tokens=12)
    lines = _warned(caplog)
    assert len(lines) == 1 and "differs from the eager step" in lines[0]
    assert broken.backend.fast.failed
    assert got[0].tokens == eager.answer_batch(img, prompt, "loop", max_new_tokens=12)[0].tokens


def _pack_args(**over):
    args = dict(d=8, H=2, Hkv=1, D=4, I=16, vocab=5, eps=1e-6, act="silu",
                layers=[dict(attn_in=1, wq=1, wk=1, wv=1, wo=1, mlp_in=1, wg=1, wu=1, wd=1)], sliding=[False],
                scaling=[0.5], final_norm=1, lm_head=1)
    return dict(args, **over)


@pytest.mark.parametrize("over, message", [
    (dict(H=3, Hkv=2), "H = 3 must be a multiple of Hkv = 2"),
    (dict(D=3), "D = 3 must be even"),
    (dict(d=0), "must be >= 1"),
    (dict(act="relu"), "act must be silu or gelu_tanh"),
    (dict(layers=[]), "at least one layer"),
    (dict(sliding=[]), "one entry per layer"),
    (dict(scaling=[0.0]), "scaling must be > 0"),
    (dict(lm_head=0), "final_norm and lm_head are required"),
    (dict(layers=[dict(attn_in=1, wq=1, wk=1, wv=1, wo=1, mlp_in=1, wg=1, wu=1)]), "wd is required"),
    (dict(layers=[dict(attn_in=1, wq=1, wk=1, wv=1, wo=1, mlp_in=1, wg=1, wu=1, wd=1, q_norm=1)]),
     "q_norm and k_norm go together"),
    (dict(layers=[dict(attn_in=1, wq=1, wk=1, wv=1, wo=1, mlp_in=1, wg=1, wu=1, wd=1, w_extra=1)]),
     "unknown weight w_extra"),
])
def test_the_host_api_refuses_a_bad_pack(over, message):
    with pytest.raises(ValueError, match=message):
        _C.DecodePack.from_ptrs(**_pack_args(**over))


@pytest.mark.parametrize("over, message", [
    (dict(B=0), "B must be >= 1"),
    (dict(n=-1), "n must be >= 0"),
    (dict(cap=[3]), "capacity 3 has no column n = 3"),
    (dict(k=[]), "one entry per layer"),
    (dict(x=0), "x and logits are required"),
    (dict(cos_full=0), "cos_full and sin_full are required"),
])
def test_the_host_api_refuses_a_bad_step(over, message):
    """Every check runs before the kernel reads an address (the addresses here point nowhere)."""
    pack = _C.DecodePack.from_ptrs(**_pack_args())
    call = dict(x=1, logits=1, B=1, n=3, k=[1], v=[1], cap=[8], cos_full=1, sin_full=1)
    with pytest.raises(ValueError, match=message):
        pack.step_ptr(**dict(call, **over))


def test_sliding_layers_need_their_rope():
    pack = _C.DecodePack.from_ptrs(**_pack_args(sliding=[True]))
    with pytest.raises(ValueError, match="sliding layers need cos_sliding"):
        pack.step_ptr(x=1, logits=1, B=1, n=0, k=[1], v=[1], cap=[4], cos_full=1, sin_full=1)


@pytest.mark.parametrize("argv", [["run", "--prompt", "x"], ["bench"], ["serve"], ["dora-node"]])
def test_every_front_end_takes_the_flag(argv):
    from edgevr.cli import build_parser

    assert build_parser(argv).parse_args(argv + ["--decode", "native"]).decode == "native"
    assert build_parser(argv).parse_args(argv).decode == "eager"
    with pytest.raises(EdgevrError, match="invalid choice: 'fast'"):
        build_parser(argv).parse_args(argv + ["--decode", "fast"])


def test_the_service_decodes_natively():
    from edgevr.session import Session

    s = Session.load("tiny-qwen2.5-vl", reasoner="random:0", decode="native", warmup=False)
    try:
        assert s.engine.describe()["decode"] == "native"
        assert s.engine.backend.fast.failed is None
    finally:
        s.close()
