"""The fast loop is exact: the same greedy tokens as the reference loop (two full passes through the
transformers model), logits within 1e-4, for every backbone, both orders, both pass-2 layouts, the ablations,
batches, LoRA."""

import pytest
import torch
from conftest import TINY, random_image, tiny_backbone

from edgevr.reasoner import resolve_reasoner
from edgevr.runtime import Engine
from edgevr.sequence import ORDERS, PASS2_LAYOUTS

PROMPTS = ["What is the person on the left doing?", "Is anyone waiting?", "Describe the scene in detail, please."]


def _close(a, b):
    assert a.tokens == b.tokens
    assert len(a.logits) == len(b.logits) == len(a.tokens)
    for x, y in zip(a.logits, b.logits):
        assert (x - y).abs().max() <= 1e-4


@pytest.mark.parametrize("name", TINY)
@pytest.mark.parametrize("order", ORDERS)
@pytest.mark.parametrize("pass2_layout", PASS2_LAYOUTS)
def test_loop_equals_naive(name, order, pass2_layout):
    bb = tiny_backbone(name)
    eng = Engine(bb, resolve_reasoner("random:7", bb), order=order, keep_logits=True, pass2_layout=pass2_layout)
    for seed, prompt in enumerate(PROMPTS):
        img = random_image(seed, size=(80 + 30 * seed, 60 + 20 * seed))
        _close(eng.answer(img, prompt, "loop", max_new_tokens=6), eng.answer(img, prompt, "naive", max_new_tokens=6))


@pytest.mark.parametrize("name", TINY)
@pytest.mark.parametrize("ablation", ["duplicate_image", "no_original", "no_mlp", "self_hint"])
@pytest.mark.parametrize("pass2_layout", PASS2_LAYOUTS)
def test_ablations_equal_naive(name, ablation, pass2_layout):
    bb = tiny_backbone(name)
    eng = Engine(bb, resolve_reasoner(None if ablation == "duplicate_image" else "random:3", bb,
                                      no_mlp=ablation == "no_mlp"), ablation=ablation, keep_logits=True,
                 pass2_layout=pass2_layout)
    img = random_image(11)
    _close(eng.answer(img, PROMPTS[0], "loop", max_new_tokens=5), eng.answer(img, PROMPTS[0], "naive", max_new_tokens=5))


@pytest.mark.parametrize("name", TINY)
@pytest.mark.parametrize("order", ["image_first", "prompt_first"])
def test_the_self_hint_control_hints_from_the_image_alone(name, order):
    """self_hint feeds the reasoner each image's own encoding: its hint is the same whatever the question (the
    loop's, from the LLM's states, changes with it in prompt_first), and pass 2 sees it in the loop's layout."""
    bb = tiny_backbone(name)
    r = resolve_reasoner("random:3", bb)
    img = random_image(4)
    seen = {}
    for ablation in (None, "self_hint"):
        eng = Engine(bb, r, order=order, ablation=ablation)
        zs, reencode = [], eng.backend.reencode
        eng.backend.reencode = lambda im, z, zs=zs, f=reencode: zs.append(z.clone()) or f(im, z)
        for q in PROMPTS[:2]:
            eng.answer(img, q, "loop", max_new_tokens=2)
        seen[ablation] = zs
    a, b = seen["self_hint"]
    assert torch.equal(a, b) and torch.equal(a, bb.encode([bb.preprocess(img)]))
    if order == "prompt_first":
        assert not torch.allclose(*seen[None])


@pytest.mark.parametrize("name", TINY)
def test_baseline_equals_transformers_generate(name):
    bb = tiny_backbone(name)
    eng = Engine(bb, keep_logits=True)
    img = random_image(5)
    ours = eng.answer(img, PROMPTS[1], "baseline", max_new_tokens=6)
    from edgevr.loop import prepare, run_naive

    im, plan = prepare(bb, img, PROMPTS[1], "image_first", None, baseline=True)
    _close(ours, run_naive(bb, None, im, plan, max_new_tokens=6))


@pytest.mark.parametrize("name", TINY)
@pytest.mark.parametrize("order", ORDERS)
def test_batch_equals_one_by_one_and_naive(name, order):
    """Rows whose shared prefixes end at different columns (prompt_first: the questions differ in length)."""
    bb = tiny_backbone(name)
    eng = Engine(bb, resolve_reasoner("random:2", bb), order=order, keep_logits=True)
    imgs = [random_image(s) for s in range(3)]
    batch = eng.answer_batch(imgs, PROMPTS, "loop", max_new_tokens=5)
    for img, prompt, b in zip(imgs, PROMPTS, batch):
        _close(b, eng.answer(img, prompt, "loop", max_new_tokens=5))
        _close(b, eng.answer(img, prompt, "naive", max_new_tokens=5))


def test_adaptive_tau_extremes():
    bb = tiny_backbone("tiny-qwen2.5-vl")
    eng = Engine(bb, resolve_reasoner("random:1", bb))
    img = random_image(3)
    loop, base = eng.answer(img, PROMPTS[0], "loop", max_new_tokens=6), eng.answer(img, PROMPTS[0], "baseline",
                                                                                   max_new_tokens=6)
    always = eng.answer(img, PROMPTS[0], "adaptive", tau=1.0, max_new_tokens=6)
    never = eng.answer(img, PROMPTS[0], "adaptive", tau=0.0, max_new_tokens=6)
    assert always.tokens == loop.tokens and not always.skipped_pass2
    assert never.tokens == base.tokens and never.skipped_pass2
    mid = eng.answer(img, PROMPTS[0], "adaptive", tau=never.first_token_prob - 1e-6, max_new_tokens=6)
    assert mid.skipped_pass2


def test_adaptive_mixed_batch_takes_each_branch():
    bb = tiny_backbone("tiny-gemma3")
    eng = Engine(bb, resolve_reasoner("random:1", bb))
    imgs = [random_image(s) for s in range(3)]
    probs = [eng.answer(i, p, "baseline", max_new_tokens=1).first_token_prob for i, p in zip(imgs, PROMPTS)]
    lo, mid, _ = sorted(probs)
    tau = (lo + mid) / 2  # between two rows, not at one: a batched row's probability may differ in its last bits
    out = eng.answer_batch(imgs, PROMPTS, "adaptive", tau=tau, max_new_tokens=4)
    assert [r.skipped_pass2 for r in out] == [p > tau for p in probs]
    for img, prompt, r in zip(imgs, PROMPTS, out):
        ref = eng.answer(img, prompt, "baseline" if r.skipped_pass2 else "loop", max_new_tokens=4)
        assert r.tokens == ref.tokens


@pytest.mark.parametrize("name", ["tiny-qwen2.5-vl", "tiny-gemma3"])
def test_loop_with_lora_equals_naive(name):
    bb = tiny_backbone(name)
    bb.add_lora()
    torch.manual_seed(0)
    with torch.no_grad():
        for p in bb.lora_parameters():
            p.normal_(0, 0.2)  # non-zero adapters, so pass 1 really differs from pass 2
    eng = Engine(bb, resolve_reasoner("random:4", bb), keep_logits=True)
    img = random_image(8)
    loop = eng.answer(img, PROMPTS[2], "loop", max_new_tokens=5)
    _close(loop, eng.answer(img, PROMPTS[2], "naive", max_new_tokens=5))
    assert "pass1_no_lora" in loop.timings_ms


def test_loop_output_depends_on_the_hint():
    bb = tiny_backbone("tiny-gemma3")
    img = random_image(1)
    a = Engine(bb, resolve_reasoner("random:1", bb), keep_logits=True).answer(img, PROMPTS[0], max_new_tokens=3)
    b = Engine(bb, resolve_reasoner("init", bb), keep_logits=True).answer(img, PROMPTS[0], max_new_tokens=3)
    c = Engine(bb, None, ablation="duplicate_image", keep_logits=True).answer(img, PROMPTS[0], max_new_tokens=3)
    assert (a.logits[0] - b.logits[0]).abs().max() > 1e-3
    assert torch.equal(b.logits[0], c.logits[0])  # zero hint == the original image twice


@pytest.mark.parametrize("name", TINY)
@pytest.mark.parametrize("order", ORDERS)
def test_a_pass1_prompt_of_its_own_equals_naive_and_only_steers_the_hint(name, order):
    """The mismatched-question control: pass 1 reads another question, pass 2 and the answer the real one. The
    fast path equals the oracle (prompt_first: the two part before the image, so pass 2 reuses less of pass 1);
    the hint is the other question's, so in image_first (causal: the image's states never see the question) the
    answer is the plain loop's, while in prompt_first it is not."""
    bb = tiny_backbone(name)
    eng = Engine(bb, resolve_reasoner("random:5", bb), order=order, keep_logits=True)
    img, other = random_image(6), "What is the person on the right doing? Tell me now."
    mism = eng.answer(img, PROMPTS[0], "loop", max_new_tokens=5, pass1_prompts=[other])
    _close(mism, eng.answer(img, PROMPTS[0], "naive", max_new_tokens=5, pass1_prompts=[other]))
    same = eng.answer(img, PROMPTS[0], "loop", max_new_tokens=5)
    diff = max((x - y).abs().max().item() for x, y in zip(mism.logits, same.logits))
    assert (diff == 0) if order == "image_first" else diff > 1e-4
    two = eng.answer_batch([img, random_image(7)], PROMPTS[:2], "loop", max_new_tokens=4,
                           pass1_prompts=[other, PROMPTS[2]])
    _close(two[1], eng.answer(random_image(7), PROMPTS[1], "naive", max_new_tokens=4, pass1_prompts=[PROMPTS[2]]))


def test_a_pass1_prompt_of_its_own_is_refused_where_pass1_could_answer():
    from edgevr.errors import EdgevrError
    from edgevr.request import Request

    bb = tiny_backbone("tiny-qwen2.5-vl")
    eng = Engine(bb, resolve_reasoner("random:5", bb))
    img = random_image(1)
    for mode in ("baseline", "adaptive"):
        with pytest.raises(EdgevrError, match="pass-1 prompt needs mode loop"):
            eng.answer(img, PROMPTS[0], mode, max_new_tokens=2, pass1_prompts=[PROMPTS[1]])
        with pytest.raises(EdgevrError, match="pass-1 prompt needs mode loop"):
            Request(PROMPTS[0], mode=mode, pass1_prompt=PROMPTS[1])
    with pytest.raises(EdgevrError, match="pass-1 prompt is empty"):
        Request(PROMPTS[0], pass1_prompt="  ")
    with pytest.raises(EdgevrError, match="2 pass-1 prompts for 1 samples"):
        eng.answer(img, PROMPTS[0], "loop", max_new_tokens=2, pass1_prompts=PROMPTS[:2])
    dup = Engine(bb, None, ablation="duplicate_image")
    with pytest.raises(EdgevrError, match="separate pass-1 prompt needs the loop's second pass"):
        dup.answer(img, PROMPTS[0], "loop", max_new_tokens=2, pass1_prompts=[PROMPTS[1]])
    req = Request(PROMPTS[0], max_new_tokens=3, pass1_prompt=PROMPTS[1])
    assert eng.answer_request(img, req).tokens == eng.answer(img, PROMPTS[0], "loop", max_new_tokens=3,
                                                             pass1_prompts=[PROMPTS[1]]).tokens
