"""Several images per prompt: pass 1 holds k image spans, each image is re-encoded with the hint from its own
span's states, pass 2 holds the k originals then the k re-encoded spans; the fast loop equals the naive reference (greedy tokens,
logits within 1e-4) for k = 2 and 4 on every backbone, both orders, each ablation, batches and LoRA."""

import json

import numpy as np
import pytest
import torch
from conftest import TINY, lora_backbone, random_image, tiny_backbone

from edgevr.reasoner import resolve_reasoner
from edgevr.runtime import Engine
from edgevr.sequence import ORDERS, build_plan

PROMPT = "Someone approaches, then waves: what happens first?"


def _frames(k, seed=0):
    return [random_image(seed + i, size=(60 + 20 * i, 56 + 8 * (i % 2))) for i in range(k)]


def _close(a, b):
    assert a.tokens == b.tokens
    assert all((x - y).abs().max() <= 1e-4 for x, y in zip(a.logits, b.logits))


@pytest.mark.parametrize("name", TINY)
@pytest.mark.parametrize("order", ORDERS)
@pytest.mark.parametrize("k", [2, 4])
def test_loop_equals_naive_with_k_images(name, order, k):
    bb = tiny_backbone(name)
    eng = Engine(bb, resolve_reasoner("random:5", bb), order=order, keep_logits=True)
    imgs = _frames(k, seed=k)
    _close(eng.answer(imgs, PROMPT, "loop", max_new_tokens=4), eng.answer(imgs, PROMPT, "naive", max_new_tokens=4))


@pytest.mark.parametrize("name", TINY)
@pytest.mark.parametrize("ablation", ["duplicate_image", "no_original", "no_mlp"])
def test_ablations_equal_naive_with_two_images(name, ablation):
    bb = tiny_backbone(name)
    r = resolve_reasoner(None if ablation == "duplicate_image" else "random:3", bb, no_mlp=ablation == "no_mlp")
    eng = Engine(bb, r, ablation=ablation, keep_logits=True)
    imgs = _frames(2, seed=9)
    _close(eng.answer(imgs, PROMPT, "loop", max_new_tokens=4), eng.answer(imgs, PROMPT, "naive", max_new_tokens=4))


def test_k_image_layout_and_one_z_per_span():
    bb = tiny_backbone("tiny-qwen2.5-vl")
    from edgevr.loop import image_states, prepare

    from edgevr import index

    imgs, plan = prepare(bb, _frames(2), PROMPT, "image_first", None, False)
    assert plan.pass2_images == ["original", "original", "reencoded", "reencoded"]
    assert plan.pass1_ids.count(bb.image_token_id) == sum(im.n_tokens for im in imgs)
    assert plan.suffix_ids.count(bb.image_token_id) == sum(im.n_tokens for im in imgs)
    # all originals, then all re-encodings, then the question: pass 1 is shared through its last original span
    p1, p2 = np.array(plan.pass1_ids), np.array(plan.pass2_ids)
    spans = [len(index.span_rows(p2, bb.image_token_id, i)) for i in range(4)]
    assert spans == [im.n_tokens for im in imgs] * 2 and index.image_blocks(p2, bb.image_token_id).max() == 4
    assert index.span_end(p1, bb.image_token_id, 1) <= plan.reuse < index.span_rows(p2, bb.image_token_id, 2)[0]
    assert plan.pass2_ids[:plan.reuse] == plan.pass1_ids[:plan.reuse]
    ids = torch.tensor([plan.pass1_ids])
    with torch.no_grad():
        out = bb.model(**bb.hf_inputs(ids, imgs), output_hidden_states=True)
    z = [image_states(bb, out.hidden_states[-1][0], ids[0], i) for i in range(2)]
    assert [t.shape[0] for t in z] == [im.n_tokens for im in imgs] and not torch.equal(z[0][:1], z[1][:1])


@pytest.mark.parametrize("name", ["tiny-qwen2.5-vl", "tiny-gemma3"])
def test_batch_of_two_image_prompts_equals_one_by_one(name):
    bb = tiny_backbone(name)
    eng = Engine(bb, resolve_reasoner("random:2", bb), keep_logits=True)
    samples = [_frames(2, seed=0), _frames(2, seed=5)]
    prompts = [PROMPT, "Who is nearer in the last frame?"]
    for got, imgs, p in zip(eng.answer_batch(samples, prompts, "loop", max_new_tokens=4), samples, prompts):
        _close(got, eng.answer(imgs, p, "loop", max_new_tokens=4))


def test_lora_with_two_images_equals_naive():
    bb = lora_backbone("tiny-gemma3")
    eng = Engine(bb, resolve_reasoner("random:4", bb), keep_logits=True)
    imgs = _frames(2, seed=3)
    _close(eng.answer(imgs, PROMPT, "loop", max_new_tokens=4), eng.answer(imgs, PROMPT, "naive", max_new_tokens=4))


def test_frame_cache_with_several_images_is_exact():
    from edgevr.framecache import FrameCache

    bb = tiny_backbone("tiny-qwen2.5-vl")
    r = resolve_reasoner("random:1", bb)
    plain, cached = Engine(bb, r), Engine(bb, r, frame_cache=FrameCache.from_mb(64))
    imgs = _frames(3)
    for i, q in enumerate([PROMPT, "Is anyone waving?"]):
        got = cached.answer(imgs, q, max_new_tokens=5)
        assert got.tokens == plain.answer(imgs, q, max_new_tokens=5).tokens and got.cache_hit == (i > 0)


def test_two_pass_loss_trains_over_k_spans():
    from edgevr.loop import prepare, two_pass_loss
    from edgevr.reasoner import VisualReasoner

    bb = tiny_backbone("tiny-llava-ov-1.5")
    r = VisualReasoner.for_backbone(bb).randomize(0).train()
    imgs, plan = prepare(bb, _frames(2), PROMPT, "image_first", None, False)
    loss, stats = two_pass_loss(bb, r, [imgs], [plan], [bb.encode_text("It waves.")])
    loss.backward()
    assert torch.isfinite(loss) and stats["n_tokens"] == len(bb.encode_text("It waves."))
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in r.parameters())


def test_too_many_images_for_the_context_is_one_clear_error():
    from edgevr.errors import EdgevrError

    bb = tiny_backbone("tiny-gemma3")
    img = bb.preprocess(random_image(0))
    with pytest.raises(EdgevrError, match=r"too long: .* with 200 images"):
        build_plan(bb, PROMPT, [img] * 200)


def test_cli_takes_repeated_images_in_order(tmp_path, capsys):
    from edgevr.cli import main

    paths = []
    for i, im in enumerate(_frames(2)):
        paths.append(tmp_path / f"f{i}.png")
        im.save(paths[-1])
    args = ["run", "--model", "tiny-qwen2.5-vl", "--prompt", PROMPT, "--max-new-tokens", "4", "--json"]
    assert main(args + ["--image", str(paths[0]), "--image", str(paths[1])]) == 0
    ab = json.loads(capsys.readouterr().out)
    assert main(args + ["--image", str(paths[1]), "--image", str(paths[0])]) == 0
    ba = json.loads(capsys.readouterr().out)
    from edgevr.datasets import load_image

    eng = Engine.load("tiny-qwen2.5-vl")
    assert ab["tokens"] == eng.answer([load_image(p) for p in paths], PROMPT, max_new_tokens=4).tokens
    assert ab["images"] == 2 and ba["tokens"] == eng.answer([load_image(p) for p in paths[::-1]], PROMPT,
                                                              max_new_tokens=4).tokens


@pytest.mark.parametrize("name", ["tiny-qwen2.5-vl", "tiny-gemma3"])
def test_onnx_artifact_gives_the_torch_loops_tokens_with_two_images(name):
    from export_fixtures import artifact, models

    from edgevr.deploy import DeployEngine

    _, _, eng = models(name)
    dep = DeployEngine(artifact(name), keep_logits=True)
    imgs = _frames(2, seed=4)
    ref, got = eng.answer(imgs, PROMPT, "loop", max_new_tokens=5), dep.answer(imgs, PROMPT, "loop", max_new_tokens=5)
    assert got.tokens == ref.tokens
    assert max(float(abs(g - r.numpy()).max()) for g, r in zip(got.logits, ref.logits)) <= 1e-3


# --- synthetic sequences whose description needs the frame order (edgevr.synth_seq) -------------------------------
def test_order_sequences_are_deterministic_and_reversing_the_frames_changes_the_reference():
    from edgevr.synth_seq import SCRIPTS, describe, make_sequence, script_states

    a, b, c = make_sequence(2, 0, (48, 36)), make_sequence(2, 0, (48, 36)), make_sequence(2, 1, (48, 36))
    assert [f.tobytes() for f in a.frames] == [f.tobytes() for f in b.frames] and a.description == b.description
    assert [f.tobytes() for f in a.frames] != [f.tobytes() for f in c.frames]
    assert len({f.tobytes() for f in a.frames}) > 1  # the frames differ: the person moves
    texts = set()
    for script in SCRIPTS:
        for reverse in (False, True):
            states = script_states(script, 5, 2, reverse)
            assert describe(states[::-1]) != describe(states)
            assert describe(states[::-1]) == describe(script_states(script, 5, 2, not reverse))
            texts.add(describe(states))
    assert len(texts) == 4
    assert describe(script_states("approach_wave", 4, 1, False)).startswith(
        "A person walks up to the robot, then waves at the robot.")
    assert describe(script_states("approach_wave", 4, 1, True)).startswith(
        "A person waves at the robot, then walks away from the robot.")
    seq = make_sequence(0, 3, (48, 36))  # the drawn frames follow the states: the person grows as it approaches
    assert seq.states[0].dist > seq.states[-1].dist


def test_eval_frames_multi_runs_on_the_order_sequences(tmp_path):
    from edgevr.eval import EvalConfig, run_eval
    from edgevr.synth_seq import make_sequence

    out = tmp_path / "r"
    cfg = EvalConfig("mementos", data="synthetic-order", synthetic_n=2, size=(48, 36), frames="multi",
                     max_frames=3, max_new_tokens=3, out=str(out))
    s = run_eval(cfg, progress=False)
    recs = [json.loads(line) for line in (out / "records.jsonl").read_text().splitlines()]
    assert s["n"] == 2 == len(recs) and s["mean_overlap"] is not None
    for i, r in enumerate(recs):
        assert r["label"] == make_sequence(i, 0, (48, 36)).description and r["prompt"].startswith("These are 3 frames")
