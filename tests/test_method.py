"""The method on all three backbones: where the hint goes, the unmerge map, the sequence contract, what
training may change, LoRA's two states, the reasoner's size and files."""

import numpy as np
import pytest
import torch
from conftest import TINY, random_image, tiny_backbone

from edgevr.errors import EdgevrError
from edgevr.loop import image_states, prepare, reencode, two_pass_loss
from edgevr.reasoner import VisualReasoner, check_compatible, load_reasoner, resolve_reasoner
from edgevr.sequence import ANSWER_CUE, ORDERS, PASS2_LAYOUTS


@pytest.mark.parametrize("name", TINY)
def test_zero_hint_reencodes_the_original_exactly(name):
    bb = tiny_backbone(name)
    img, _ = prepare(bb, random_image(1), "What is happening?", "image_first", None, False)
    r = VisualReasoner.for_backbone(bb).eval()  # untrained: zero unmerger
    z = torch.randn(img.n_tokens, bb.llm_width)
    with torch.no_grad():
        assert torch.equal(reencode(bb, r, img, z), bb.encode([img]))
        r.randomize(0)
        assert not torch.allclose(reencode(bb, r, img, z), bb.encode([img]))


def _bypass_encoder_blocks(bb):
    v = bb.model.model.visual if bb.kind != "gemma3" else bb.model.model.vision_tower.encoder
    if bb.kind == "gemma3":
        v.layers = torch.nn.ModuleList()
    else:
        v.blocks = torch.nn.ModuleList()


@pytest.mark.parametrize("name", TINY)
def test_hint_on_token_k_patches_changes_only_token_k(name):
    bb = tiny_backbone(name)
    _bypass_encoder_blocks(bb)
    img, _ = prepare(bb, random_image(2, (150, 100)), "Look", "image_first", None, False)
    pt, ps = bb.patch_map(img)
    assert pt.shape == ps.shape == (img.n_patches,)
    assert int(pt.max()) == img.n_tokens - 1 and int(ps.max()) == bb.slots - 1
    with torch.no_grad():
        base = bb.encode([img])
        for k in (0, img.n_tokens // 2, img.n_tokens - 1):
            hint = torch.zeros(img.n_patches, bb.vision_width)
            hint[pt == k] = torch.randn(int((pt == k).sum()), bb.vision_width)
            with bb.hinted(lambda pe: pe + hint):
                out = bb.encode([img])
            changed = (out - base).abs().amax(-1) > 1e-6
            assert changed.nonzero().flatten().tolist() == [k]


@pytest.mark.parametrize("name", TINY)
def test_one_step_trains_only_reasoner_and_lora_through_the_frozen_encoder(name):
    bb = tiny_backbone(name)
    bb.add_lora()
    r = VisualReasoner.for_backbone(bb).randomize(3).train()
    frozen = {n: p.detach().clone() for n, p in bb.model.named_parameters() if "lora_" not in n}
    lora_before = [p.detach().clone() for p in bb.lora_parameters()]
    reasoner_before = {n: p.detach().clone() for n, p in r.named_parameters()}
    params = list(r.parameters()) + bb.lora_parameters()
    opt = torch.optim.AdamW(params, lr=1e-2)
    imgs, plans = zip(*[prepare(bb, random_image(s), q, "image_first", None, False)
                        for s, q in [(0, "Who waits?"), (1, "Is someone signalling?")]])
    loss, stats = two_pass_loss(bb, r, list(imgs), list(plans), [bb.encode_text("A) yes"), bb.encode_text("B")])
    loss.backward()
    assert r.w1.weight.grad.abs().sum() > 0 and r.unmerge.weight.grad.abs().sum() > 0
    assert stats["n_tokens"] == len(bb.encode_text("A) yes")) + len(bb.encode_text("B"))
    opt.step()
    for n, p in bb.model.named_parameters():
        if "lora_" not in n:
            assert p.grad is None and torch.equal(p, frozen[n]), n
    assert all(not torch.equal(a, b) for a, b in zip(lora_before, bb.lora_parameters())
               if a.abs().sum() > 0)  # LoRA-A moves (B starts at zero and moves too)
    assert any(not torch.equal(a, b) for a, b in zip(lora_before, bb.lora_parameters()))
    assert all(not torch.equal(p, reasoner_before[n]) for n, p in r.named_parameters())


@pytest.mark.parametrize("name", TINY)
@pytest.mark.parametrize("order", ORDERS)
@pytest.mark.parametrize("pass2_layout", PASS2_LAYOUTS)
def test_pass2_shares_pass1_up_to_the_last_original_image(name, order, pass2_layout):
    from edgevr import index
    from edgevr.driver import layout
    from edgevr.runtime import Engine

    bb = tiny_backbone(name)
    img, plan = prepare(bb, random_image(4), "Which person wants help?", order, None, False, pass2_layout)
    p1, p2, n = plan.pass1_ids, plan.pass2_ids, plan.reuse
    end1 = index.span_end(np.array(p1), bb.image_token_id, 0)  # one past pass 1's (last) original span
    assert p2[:n] == p1[:n] and p1[n:n + 1] != p2[n:n + 1]  # the longest common prefix
    assert p1.count(bb.image_token_id) == img.n_tokens and p2.count(bb.image_token_id) == 2 * img.n_tokens
    if pass2_layout == "suffix":  # the second image after the assistant cue: all of pass 1 is shared
        assert n == len(p1) and p2[n:] == bb.encode_text(bb.image_span(img.n_tokens) + ANSWER_CUE)
    else:  # both images in the user turn: pass 2 is pass 1 with a second span right after the original
        assert end1 <= n < end1 + len(bb.encode_text(bb.image_span(img.n_tokens)))
        assert p2[-(len(p1) - end1):] == p1[end1:]  # the question (image_first) and the assistant cue follow
    ids1, ids2 = np.array([p1]), np.array([p2])
    pos1, pos2 = bb.positions(ids1, np.ones_like(ids1), [img]), bb.positions(ids2, np.ones_like(ids2), [img, img])
    assert np.array_equal(pos2[..., :n], pos1[..., :n])
    # the driver's pass 2: pass 1's shared prefix (its cache), then the suffix; pass 2 token for token and position
    # for position
    seq1, seq2 = layout(Engine(bb).backend, [[img]], [plan], pass2=True)
    assert np.array_equal(seq1.ids, ids1) and np.array_equal(seq1.positions, pos1)
    assert seq2.L1 == n and seq2.mask.all() and seq2.ids[0].tolist() == p2 and np.array_equal(seq2.positions, pos2)
    # pass 1 is exactly the plain model's prompt
    base = prepare(bb, random_image(4), "Which person wants help?", order, None, True)[1]
    assert base.pass1_ids == plan.pass1_ids and base.pass2_ids is None


def test_orders_differ_and_image_first_puts_the_image_before_the_question():
    bb = tiny_backbone("tiny-qwen2.5-vl")
    a = prepare(bb, random_image(0), "QUESTION", "image_first", None, False)[1].pass1_ids
    b = prepare(bb, random_image(0), "QUESTION", "prompt_first", None, False)[1].pass1_ids
    q = bb.encode_text("QUESTION")
    where = lambda ids: next(i for i in range(len(ids)) if ids[i:i + len(q)] == q)  # noqa: E731
    assert a.index(bb.image_token_id) < where(a) and b.index(bb.image_token_id) > where(b)


@pytest.mark.parametrize("name", TINY)
def test_ablation_layouts(name):
    bb = tiny_backbone(name)
    img = bb.preprocess(random_image(0))
    from edgevr.sequence import build_plan

    dup = build_plan(bb, "Q?", img, ablation="duplicate_image")
    assert dup.pass2_images == ["original", "original"] and not dup.needs_reasoner
    no_orig = build_plan(bb, "Q?", img, ablation="no_original")
    assert no_orig.pass2_images == ["reencoded"] and no_orig.pass2_ids == no_orig.pass1_ids
    assert not no_orig.prefix_reuse
    with pytest.raises(EdgevrError):
        build_plan(bb, "   ", img)


def _lora_states(bb):
    """Record, per LLM forward, whether the adapters were active."""
    from peft.tuners.lora import LoraLayer

    layer = next(m for n, m in bb.model.named_modules() if isinstance(m, LoraLayer) and "language_model" in n)
    seen = []
    layer.register_forward_hook(lambda m, a, o: seen.append(not m.disable_adapters))
    return seen


def test_lora_is_on_in_pass1_and_off_in_pass2():
    bb = tiny_backbone("tiny-qwen2.5-vl")
    bb.add_lora()
    seen = _lora_states(bb)
    r = VisualReasoner.for_backbone(bb).randomize(0)
    img, plan = prepare(bb, random_image(0), "Q?", "image_first", None, False)
    two_pass_loss(bb, r, [img], [plan], [bb.encode_text("A")])
    assert seen == [True, False]
    from edgevr.runtime import Engine

    seen.clear()
    Engine(bb, r.eval()).answer(random_image(0), "Q?", "loop", max_new_tokens=3)
    assert seen[0] is True and not any(seen[1:]) and len(seen) >= 3


def test_reasoner_is_under_1_7_percent_of_the_7b_backbone():
    from edgevr.backbones import ADAPTERS
    from edgevr.backbones.load import shape_only_model

    model, kind = shape_only_model("qwen2.5-vl-7b")
    backbone = sum(p.numel() for p in model.parameters())
    assert 8.0e9 < backbone < 8.5e9
    cfg = model.config
    with torch.device("meta"):
        r = VisualReasoner(__import__("edgevr.reasoner", fromlist=["x"]).ReasonerConfig(
            kind, cfg.text_config.hidden_size, cfg.vision_config.hidden_size, ADAPTERS[kind].slots))
    n = sum(p.numel() for p in r.parameters())
    assert r.unmerge.out_features == 4 * 1280
    assert n / backbone < 0.017


def test_reasoner_round_trip_and_mismatch(tmp_path):
    bb = tiny_backbone("tiny-qwen2.5-vl")
    r = resolve_reasoner("random:5", bb)
    r.save(tmp_path / "r")
    back = load_reasoner(tmp_path / "r")
    assert all(torch.equal(a, b) for a, b in zip(r.state_dict().values(), back.state_dict().values()))
    assert back.cfg == r.cfg
    with pytest.raises(EdgevrError, match="built for backbone 'qwen2_5_vl'"):
        check_compatible(back, tiny_backbone("tiny-gemma3"))
    with pytest.raises(EdgevrError, match="reasoner.json"):
        load_reasoner(tmp_path)
    (tmp_path / "r" / "reasoner.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(EdgevrError):
        load_reasoner(tmp_path / "r")


def test_random_reasoner_hint_is_nonzero_and_seeded():
    bb = tiny_backbone("tiny-gemma3")
    img = bb.preprocess(random_image(0))
    pt, ps = bb.patch_map(img)
    z = torch.randn(img.n_tokens, bb.llm_width)
    a, b, c = (resolve_reasoner(s, bb).hint(z, pt, ps) for s in ("random:1", "random:1", "random:2"))
    assert a.abs().mean() > 1e-2 and torch.equal(a, b) and not torch.equal(a, c)
    # Gemma: one token's hint row is replicated onto its 4x4 patch block
    assert torch.equal(a[0], a[1]) and torch.equal(a[0], a[bb.patches_side])


def test_image_states_are_the_last_layer_states_at_image_tokens():
    bb = tiny_backbone("tiny-qwen2.5-vl")
    img, plan = prepare(bb, random_image(0), "Q?", "image_first", None, False)
    ids = torch.tensor([plan.pass1_ids])
    with torch.no_grad():
        out = bb.model(**bb.hf_inputs(ids, [img]), output_hidden_states=True)
    z = image_states(bb, out.hidden_states[-1][0], ids[0])
    assert z.shape == (img.n_tokens, bb.llm_width)
    ids2 = torch.tensor([plan.pass2_ids])
    fake = torch.arange(ids2.shape[1], dtype=torch.float)[:, None].expand(-1, 3)
    second = image_states(bb, fake, ids2[0], image_index=1)[:, 0].long().tolist()
    assert second == [i for i in range(plan.reuse, ids2.shape[1]) if plan.pass2_ids[i] == bb.image_token_id]


@pytest.mark.parametrize("name", TINY)
@pytest.mark.parametrize("pass2_layout", PASS2_LAYOUTS)
@pytest.mark.parametrize("ablation", [None, "self_hint"])
def test_the_trainers_pass2_is_the_loops(name, pass2_layout, ablation):
    """two_pass_loss on the loop's own greedy answer is the loop's negative log-likelihood of it: the trainer reads
    the same sequence contract as the runtime, in either layout (and trains the self-hint control's reasoner on the
    control's own z)."""
    from edgevr.runtime import Engine

    bb = tiny_backbone(name)
    r = resolve_reasoner("random:4", bb).eval()
    eng = Engine(bb, r, keep_logits=True, pass2_layout=pass2_layout, ablation=ablation)
    got = eng.answer(random_image(6), "Who is waiting?", "loop", max_new_tokens=5)
    img, plan = prepare(bb, random_image(6), "Who is waiting?", "image_first", ablation, False, pass2_layout)
    with torch.no_grad():
        loss, stats = two_pass_loss(bb, r, [img], [plan], [got.tokens], reduction="sum")
    nll = -sum(float(torch.log_softmax(x.double(), -1)[t]) for x, t in zip(got.logits, got.tokens))
    assert stats["n_tokens"] == len(got.tokens) and float(loss) == pytest.approx(nll, abs=1e-3)
