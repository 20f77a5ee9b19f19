"""Structured outputs (edgevr.constraint): every constrained answer satisfies its constraint (random tiny models give
adversarial logits), the mask changes nothing where the free answer already satisfies it, the fast loop equals the
naive oracle and the onnx backend the torch one under a constraint, and bad constraints are one line."""

import json
import re

import jsonschema
import pytest

pytest.importorskip("llguidance")  # the structured extra (Python >= 3.11)

from conftest import TINY, random_image, tiny_backbone
from export_fixtures import artifact
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from edgevr.cli import main
from edgevr.constants import ACTIONS
from edgevr.constraint import Constraint, action_schema, tokenizer
from edgevr.errors import EdgevrError
from edgevr.reasoner import resolve_reasoner
from edgevr.request import Request
from edgevr.runtime import Engine

PROMPT = "Where should the robot go next? Reply with JSON."
ROBOT = {"type": "object", "properties": {"ok": {"type": "boolean"},
                                          "speed": {"type": "integer", "minimum": 0, "maximum": 9},
                                          "target": {"enum": ["door", "table", "person"]}},
         "required": ["ok", "speed", "target"], "additionalProperties": False}
BOUNDED = [Constraint.json_schema(action_schema(ACTIONS)), Constraint.json_schema(ROBOT),
           Constraint.regex(r"(yes|no), [0-9]{1,2}"), Constraint.choice(["left", "right", "stay here"]),
           Constraint.lark('start: "go " DIR\nDIR: "north" | "south"')]
SLOW = settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@pytest.fixture(scope="module", params=TINY)
def engine(request):
    bb = tiny_backbone(request.param)
    return Engine(bb, resolve_reasoner("random:1", bb))


def satisfied(c: Constraint, text: str) -> bool:
    if c.schema is not None:
        try:
            jsonschema.validate(json.loads(text), c.schema)
        except (ValueError, jsonschema.ValidationError):
            return False
        return True
    if c.kind == "regex":
        return re.fullmatch(c.spec, text) is not None
    if c.kind == "choice":
        return text in c.spec
    return re.fullmatch(r"go (north|south)", text) is not None


def ends(eng, r) -> bool:
    return bool(r.tokens) and r.tokens[-1] in eng.eos_ids


# --- every answer satisfies its constraint ------------------------------------------------------------------------
@pytest.mark.parametrize("mode", ["baseline", "loop", "adaptive", "naive"])
def test_every_constrained_answer_satisfies_its_constraint(engine, mode):
    for i, c in enumerate(BOUNDED):
        r = engine.answer(random_image(i), PROMPT, mode, max_new_tokens=64, constraint=c)
        assert ends(engine, r), (c, r.answer)  # a bounded structure ends well inside 64 tokens
        assert satisfied(c, r.answer), (c, r.answer)
        assert not any(t in engine.eos_ids for t in r.tokens[:-1])


def test_free_answers_of_random_models_do_not_satisfy_these_constraints(engine):
    """The models are adversarial: without the mask their answers satisfy none of them (so the test above tests)."""
    for i, c in enumerate(BOUNDED):
        assert not satisfied(c, engine.answer(random_image(i), PROMPT, "loop", max_new_tokens=64).answer)


@SLOW
@given(options=st.lists(st.text("abcxyz019 -", min_size=1, max_size=8), min_size=1, max_size=4, unique=True),
       seed=st.integers(0, 50))
def test_a_choice_answer_is_one_of_the_choices(engine, options, seed):
    r = engine.answer(random_image(seed), PROMPT, "loop", max_new_tokens=12, constraint=Constraint.choice(options))
    assert ends(engine, r) and r.answer in options


@SLOW
@given(seed=st.integers(0, 50), n=st.integers(1, 5), alphabet=st.sampled_from(["[a-c]", "[0-9]", "(ab|ba)", " ?x"]))
def test_a_regex_answer_matches_it(engine, seed, n, alphabet):
    pattern = f"{alphabet}{{{n}}}"
    r = engine.answer(random_image(seed), PROMPT, "baseline", max_new_tokens=16, constraint=Constraint.regex(pattern))
    assert ends(engine, r) and re.fullmatch(pattern, r.answer), (pattern, r.answer)


def test_json_object_answers_are_objects_or_cut_by_length(engine):
    c = Constraint.json_object()
    for seed in range(3):
        r = engine.answer(random_image(seed), PROMPT, "loop", max_new_tokens=24, constraint=c)
        if ends(engine, r):
            assert isinstance(json.loads(r.answer), dict)
        else:
            assert len(r.tokens) == 24 and r.answer.startswith("{")


# --- the mask changes nothing it need not change --------------------------------------------------------------------
@SLOW
@given(seed=st.integers(0, 100), n=st.integers(1, 10), widen=st.integers(0, 40))
def test_a_free_answer_that_satisfies_the_constraint_is_unchanged(engine, seed, n, widen):
    """A grammar of token ranges that holds the free answer's tokens (and others: the mask is not forcing) gives
    token for token the free answer, its end-of-sequence included."""
    img = random_image(seed)
    free = engine.answer(img, PROMPT, "loop", max_new_tokens=n)
    body = [t for t in free.tokens if t not in engine.eos_ids]
    lo, hi = (min(body) - widen, max(body) + widen) if body else (0, 10)
    eos, lo, hi = min(engine.eos_ids), max(lo, 0), min(hi, len(engine.bb.tokenizer) - 1)
    ranges = [f"{a}-{b}" for a, b in ((lo, min(hi, eos - 1)), (max(lo, eos + 1), hi)) if a <= b]
    c = Constraint.lark(f"start: <[{','.join(ranges)}]>*")
    got = engine.answer(img, PROMPT, "loop", max_new_tokens=n, constraint=c)
    assert got.tokens == free.tokens
    assert got.first_token_prob >= free.first_token_prob - 1e-6  # renormalized over the allowed tokens


def test_the_adaptive_decision_reads_the_first_tokens_probability_under_the_constraint(engine):
    img = random_image(4)
    free = engine.answer(img, PROMPT, "adaptive", tau=0.9, max_new_tokens=4)
    forced = engine.answer(img, PROMPT, "adaptive", tau=0.9, max_new_tokens=30,
                           constraint=Constraint.json_schema(action_schema(ACTIONS)))
    assert free.first_token_prob < 0.9 and not free.skipped_pass2
    assert forced.first_token_prob == pytest.approx(1.0) and forced.skipped_pass2  # "{" is the only token allowed
    assert forced.answer == engine.answer(img, PROMPT, "baseline", max_new_tokens=30,
                                          constraint=Constraint.json_schema(action_schema(ACTIONS))).answer


def test_max_new_tokens_inside_a_structure_is_length_with_the_partial_text(engine):
    from edgevr.session import Session

    c = Constraint.json_schema(action_schema(ACTIONS))
    with Session(engine, warmup=False) as s:
        cut = s.answer(random_image(0), PROMPT, max_new_tokens=5, constraint=c)
        full = s.answer(random_image(0), PROMPT, max_new_tokens=40, constraint=c)
    assert cut.finish_reason == "length" and len(cut.tokens) == 5 and not any(t in engine.eos_ids for t in cut.tokens)
    assert full.finish_reason == "stop" and full.answer.startswith(cut.answer) and full.tokens[:5] == cut.tokens
    assert json.loads(full.answer)["action"] in ACTIONS


# --- the loop, the oracle, batches, the two backends ------------------------------------------------------------
@pytest.mark.parametrize("c", BOUNDED + [Constraint.json_object()], ids=lambda c: c.kind)
def test_constrained_loop_equals_constrained_naive(engine, c):
    for seed in range(2):
        img = random_image(seed, (80 + 40 * seed, 60))
        loop = engine.answer(img, PROMPT, "loop", max_new_tokens=24, constraint=c)
        naive = engine.answer(img, PROMPT, "naive", max_new_tokens=24, constraint=c)
        assert loop.tokens == naive.tokens and loop.answer == naive.answer


def test_a_batch_takes_one_constraint_per_row(engine):
    imgs = [random_image(20 + i) for i in range(4)]
    rows = [BOUNDED[0], None, BOUNDED[3], BOUNDED[1]]
    batch = engine.answer_batch(imgs, [PROMPT] * 4, "loop", max_new_tokens=40, constraint=rows)
    alone = [engine.answer(im, PROMPT, "loop", max_new_tokens=40, constraint=c) for im, c in zip(imgs, rows)]
    assert [r.tokens for r in batch] == [r.tokens for r in alone]
    assert [r.answer for r in batch] == [r.answer for r in alone]


def test_torch_equals_onnx_under_a_constraint():
    from edgevr.engine import EngineSpec, open_engine

    art = str(artifact("tiny-qwen2.5-vl"))
    t = open_engine(EngineSpec(model="tiny-qwen2.5-vl", reasoner="random:0"))
    o = open_engine(EngineSpec(backend="onnx", artifact=art, model="tiny-qwen2.5-vl", cache_mb=8))
    for mode in ("baseline", "loop", "adaptive"):
        for i, c in enumerate(BOUNDED):
            a, b = (e.answer(random_image(i), PROMPT, mode, max_new_tokens=64, constraint=c) for e in (t, o))
            assert a.tokens == b.tokens and a.answer == b.answer and satisfied(c, b.answer)
            assert a.skipped_pass2 == b.skipped_pass2
    hit = o.answer(random_image(0), PROMPT, "loop", max_new_tokens=40, constraint=BOUNDED[0])  # frame cache hit
    assert hit.cache_hit and hit.tokens == t.answer(random_image(0), PROMPT, "loop", max_new_tokens=40,
                                                    constraint=BOUNDED[0]).tokens


# --- bad constraints: one line, before any work -------------------------------------------------------------------
@pytest.mark.parametrize("kind, spec, needle", [
    ("regex", "a(", "invalid regex"), ("regex", "", "non-empty string"), ("json_schema", '{"type":', "not valid JSON"),
    ("json_schema", {"type": "objekt"}, "invalid json_schema"), ("json_schema", [1], "must be a JSON object"),
    ("choice", [], "non-empty list"), ("choice", "yes", "non-empty list"), ("choice", ["a", ""], "non-empty string"),
    ("grammar", "start: foo", "invalid grammar"), ("yaml", "x", "unknown constraint 'yaml'"),
    ("json_object", {"type": "object"}, "takes no schema"),
])
def test_a_bad_constraint_is_one_line(kind, spec, needle):
    with pytest.raises(EdgevrError) as e:
        Constraint(kind, spec)
    assert needle in str(e.value) and "\n" not in str(e.value)


def test_a_request_takes_only_a_constraint():
    with pytest.raises(EdgevrError, match="must be an edgevr.constraint.Constraint"):
        Request("q?", constraint={"type": "object"})
    assert Request("q?", constraint=Constraint.regex("a+")).constraint == Constraint.regex("a+")


@pytest.mark.parametrize("flags, needle", [
    (["--regex", "("], "invalid regex"), (["--choice", ","], "every choice must be a non-empty string"),
    (["--json-schema", "missing.json"], "no such schema file"), (["--grammar", "missing.lark"], "no such grammar"),
])
def test_run_refuses_a_bad_constraint_in_one_line(tmp_path, capsys, flags, needle):
    random_image(0).save(tmp_path / "f.png")
    code = main(["run", "--model", "tiny-qwen2.5-vl", "--image", str(tmp_path / "f.png"), "--prompt", "q?", *flags])
    err = capsys.readouterr().err
    assert code == 2 and needle in err and len(err.strip().splitlines()) == 1


def test_run_answers_under_each_kind_of_constraint(tmp_path, capsys):
    random_image(0).save(tmp_path / "f.png")
    (tmp_path / "s.json").write_text(json.dumps(ROBOT))
    base = ["run", "--model", "tiny-gemma3", "--reasoner", "random:0", "--image", str(tmp_path / "f.png"),
            "--prompt", PROMPT, "--max-new-tokens", "64", "--json"]
    for flags, c in [(["--json-schema", str(tmp_path / "s.json")], Constraint.json_schema(ROBOT)),
                     (["--choice", "yes,no,maybe"], Constraint.choice(["yes", "no", "maybe"])),
                     (["--regex", "(yes|no), [0-9]{1,2}"], BOUNDED[2])]:
        assert main(base + flags) == 0
        out = json.loads(capsys.readouterr().out)
        assert out["finish_reason"] == "stop" and satisfied(c, out["answer"]) and out["constraint"]["kind"] == c.kind


def test_the_tokenizer_ends_only_with_the_models_eos():
    bb = tiny_backbone("tiny-qwen2.5-vl")
    tok = tokenizer(bb.tokenizer_json(), bb.eos_ids)
    assert sorted(tok.eos_tokens) == sorted(bb.eos_ids) and tok.vocab_size == len(bb.tokenizer)
