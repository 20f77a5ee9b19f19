"""EngineSpec(decode="compiled"): the decode step as one torch.compile'd graph over the KV buffers (edgevr.compiled).
It answers what the eager step answers (tokens, logits within 1e-4 in fp32) on every backbone, through the frame
cache's forks and the loop's cropped pass-1 prefix, compiles one graph for every cache capacity, and where its
first step is not the eager step's it says so in one line and decodes eagerly. One compiled engine per backbone
(module scope): the first compile takes seconds, later ones load from the on-disk cache."""

import logging

import numpy as np
import pytest
import torch
from conftest import TINY, random_image

from edgevr import compiled
from edgevr.engine import EngineSpec, open_engine
from edgevr.errors import EdgevrError

torch.set_num_threads(1)
MODES = ["baseline", "loop", "adaptive"]


@pytest.fixture(scope="module", params=TINY)
def engines(request):
    """(eager, compiled) engines of one tiny backbone, on the same weights."""
    eager = open_engine(EngineSpec(model=request.param, keep_logits=True))
    fast = open_engine(EngineSpec(model=request.param, keep_logits=True, decode="compiled"), bb=eager.bb,
                       reasoner=eager.reasoner)
    return eager, fast


def same_answers(eager, fast, images, prompts, mode, **kw):
    want = eager.answer_batch(images, prompts, mode, max_new_tokens=12, **kw)
    calls = fast.backend.fast.calls
    got = fast.answer_batch(images, prompts, mode, max_new_tokens=12, **kw)
    assert fast.backend.fast.calls > calls, "the compiled step did not run"
    for w, g in zip(want, got):
        assert g.tokens == w.tokens
        assert len(g.logits) == len(w.logits)
        for a, b in zip(w.logits, g.logits):
            np.testing.assert_allclose(np.asarray(b), np.asarray(a), atol=1e-4, rtol=0)


def test_default_is_eager():
    assert EngineSpec().decode == "eager"
    with pytest.raises(EdgevrError, match="unknown decode step 'fast'"):
        EngineSpec(decode="fast")


@pytest.mark.parametrize("mode", MODES)
def test_compiled_step_answers_as_the_eager_step(engines, mode):
    eager, fast = engines
    same_answers(eager, fast, [random_image(1)], ["What is in the picture?"], mode)
    assert fast.backend.fast.failed is None and fast.describe()["notes"] == []


def test_batches_prompts_and_capacities_share_one_graph(engines):
    """Left-padded rows of different lengths, then a forced decode past the cache's headroom (it reallocates):
    the same answers, and no graph beyond one per batch size."""
    eager, fast = engines
    same_answers(eager, fast, [random_image(2)], ["Hi"], "baseline")  # batch 1 compiled (or loaded)
    graphs = torch._dynamo.utils.counters["stats"]["unique_graphs"]
    same_answers(eager, fast, [random_image(3)], ["A much longer question about the colours of this picture?"],
                 "loop", force_tokens=list(range(40, 140)))
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == graphs, "a new capacity recompiled"
    same_answers(eager, fast, [random_image(4), random_image(5)], ["Short?", "A longer second question here?"],
                 "loop")


def test_frame_cache_forks_and_crops_stay_exact(engines):
    """The frame cache hands out forks of its cached pass-1 prefix; decoding on one must not touch the entry."""
    eager, fast = engines
    cached = open_engine(EngineSpec(model=fast.bb.name, keep_logits=True, decode="compiled", cache_mb=64),
                         bb=fast.bb, reasoner=fast.reasoner)
    img = random_image(6)
    for prompt in ["What is it?", "What is it?", "Where is it?"]:  # a miss, a hit, a hit on the image only
        for mode in ("loop", "adaptive"):
            same_answers(eager, cached, [img], [prompt], mode)


def test_a_step_that_differs_turns_itself_off_in_one_line(engines, monkeypatch, caplog):
    eager, fast = engines
    broken = open_engine(EngineSpec(model=fast.bb.name, keep_logits=True, decode="compiled"), bb=fast.bb,
                         reasoner=fast.reasoner)
    monkeypatch.setattr(compiled, "tolerance", lambda dtype: -1.0)  # every difference is too big
    img, prompt = [random_image(7)], ["What is it?"]
    with caplog.at_level(logging.WARNING, logger="edgevr"):
        got = broken.answer_batch(img, prompt, "loop", max_new_tokens=12)
    lines = [r.getMessage() for r in caplog.records if "--decode compiled is off" in r.getMessage()]
    assert len(lines) == 1 and "eagerly" in lines[0]
    assert broken.describe()["notes"] and broken.backend.fast.failed
    assert got[0].tokens == eager.answer_batch(img, prompt, "loop", max_new_tokens=12)[0].tokens


def test_onnx_refuses_compile_decode():
    with pytest.raises(EdgevrError, match="--decode compiled"):
        open_engine(EngineSpec(backend="onnx", artifact="no-such-artifact", decode="compiled"))


def test_the_inductor_cache_is_per_user_and_overridable(monkeypatch, tmp_path):
    monkeypatch.delenv(compiled.CACHE_ENV, raising=False)
    monkeypatch.setattr(compiled, "_USER_INDUCTOR_DIR", None)
    assert compiled.cache_dir().parts[-3:] == (".cache", "edgevr", "inductor")
    monkeypatch.setattr(compiled, "_USER_INDUCTOR_DIR", str(tmp_path / "theirs"))  # a TORCHINDUCTOR_CACHE_DIR of the user's
    assert compiled.cache_dir() == tmp_path / "theirs"
    monkeypatch.setenv(compiled.CACHE_ENV, str(tmp_path))
    assert compiled.cache_dir() == tmp_path


def test_cli_flag_reaches_the_spec():
    from edgevr.cli import add_run_parser
    from edgevr.cliargs import Parser

    p = Parser(prog="edgevr")
    add_run_parser(p.add_subparsers(dest="cmd"))
    assert p.parse_args(["run", "--prompt", "x", "--decode", "compiled"]).decode == "compiled"
    assert p.parse_args(["run", "--prompt", "x"]).decode == "eager"
