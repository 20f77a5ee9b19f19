"""The index math (edgevr/index.py, numpy) equals transformers' own: Qwen2.5-VL's get_rope_index for whole
and left-padded batches, Gemma 3's bidirectional-image / sliding-window masks; the patch maps and the decode
steps agree with what they stand for."""

import numpy as np
import pytest
import torch
from conftest import random_image, tiny_backbone

from edgevr import index
from edgevr.driver import layout, pad_left
from edgevr.sequence import ORDERS, build_plan


def _plans(bb, sizes, order="image_first"):
    imgs = [bb.preprocess(random_image(i, s)) for i, s in enumerate(sizes)]
    prompts = ["Is the path clear?", "Who waves?", "Anyone near the door on the left?"]
    return imgs, [build_plan(bb, prompts[i % 3], im, order=order) for i, im in enumerate(imgs)]


@pytest.mark.parametrize("order", ORDERS)
def test_mrope_positions_equal_get_rope_index_with_padding(order):
    bb = tiny_backbone("tiny-qwen2.5-vl")
    imgs, plans = _plans(bb, [(120, 90), (200, 60), (60, 140)], order)
    ids, mask = pad_left([p.pass2_ids for p in plans], bb.pad_id)
    grids = [im.grid for im in imgs for _ in range(2)]
    ref, _ = bb.model.model.get_rope_index(torch.from_numpy(ids), mm_token_type_ids=torch.from_numpy(
        (ids == bb.image_token_id).astype(np.int64)), image_grid_thw=torch.tensor(grids),
        attention_mask=torch.from_numpy(mask))
    got = index.mrope_positions(ids, mask, bb.image_token_id, grids, 2)
    assert np.array_equal(got, ref.numpy())


def _hf_gemma_full_mask(bb, ids):
    from transformers import Gemma3ForConditionalGeneration

    t = torch.from_numpy(ids)
    embeds = bb.model.get_input_embeddings()(t)
    masks = Gemma3ForConditionalGeneration.create_masks_for_generate(
        bb.config, embeds, torch.ones_like(t), None, torch.arange(t.shape[1])[None],
        token_type_ids=(t == bb.image_token_id).long())
    return {k: v.numpy() for k, v in masks.items()}


def test_gemma_masks_equal_transformers_for_every_chunk():
    bb = tiny_backbone("tiny-gemma3")
    bb.model.config.get_text_config().sliding_window = 24  # shorter than the sequence: the window matters
    _, plans = _plans(bb, [(120, 90)])
    ids = np.array([plans[0].pass2_ids])
    ref = _hf_gemma_full_mask(bb, ids)
    L, L1 = ids.shape[1], len(plans[0].pass1_ids)
    for q_len in (L, L - L1, 1):
        full, sliding = index.gemma_masks(ids, None, q_len, bb.image_token_id, 24)
        assert np.array_equal(full, ref["full_attention"][..., L - q_len:, :])
        assert np.array_equal(sliding, ref["sliding_attention"][..., L - q_len:, :])
    # a bidirectional image block really is in there, and the window really cuts
    assert full.sum() > np.tril(np.ones((L, L))).sum() or q_len == 1
    assert (ref["sliding_attention"] != ref["full_attention"]).any()


def test_decode_masks_equal_a_full_rebuild_for_a_text_query():
    bb = tiny_backbone("tiny-gemma3")
    _, plans = _plans(bb, [(120, 90), (80, 80)])
    ids, mask = pad_left([p.pass2_ids + [5, 6] for p in plans], bb.pad_id)
    for window in (7, 1000):
        full, sliding = index.gemma_masks(ids, mask, 1, bb.image_token_id, window)
        f2, s2 = index.decode_masks(mask, window)
        assert np.array_equal(full, f2) and np.array_equal(sliding, s2)


def test_patch_maps_cover_every_token_with_all_its_slots():
    tok, slot = index.merge_patch_map(48, 4)
    assert np.array_equal(np.bincount(tok), np.full(12, 4)) and set(slot) == {0, 1, 2, 3}
    tok, slot = index.pool_patch_map(8, 2)  # 4x4 patches per token, row-major
    assert tok[0] == tok[3] == tok[8 * 3] == 0 and tok[4] == 1 and tok[8 * 4] == 2 and not slot.any()


def test_span_rows_and_end():
    ids = np.array([1, 9, 9, 2, 9, 9, 9, 3])
    assert np.array_equal(index.span_rows(ids, 9, 0), [1, 2]) and np.array_equal(index.span_rows(ids, 9, 1), [4, 5, 6])
    assert index.span_end(ids, 9, 0) == 3 and index.span_end(ids, 9, 1) == 7


@pytest.mark.parametrize("name", ["tiny-qwen2.5-vl", "tiny-gemma3", "tiny-llava-ov-1.5"])
@pytest.mark.parametrize("order", ORDERS)
def test_pass2_positions_start_with_pass1s(name, order):
    """A left-padded batch: pass 2 is pass 1's first columns up to the widest row's shared prefix (a narrower row
    masks off its pass-1 columns past its own) + the suffix, and each row's real columns are that row's pass 2
    alone, positions included."""
    from edgevr.runtime import TorchBackend

    bb = tiny_backbone(name)
    be = TorchBackend(bb)
    imgs, plans = _plans(bb, [(120, 90), (90, 60)], order)
    rows = [[im] for im in imgs]
    (one, none), (first, two) = layout(be, rows, plans, pass2=False), layout(be, rows, plans, pass2=True)
    assert none is None and np.array_equal(first.ids, one.ids) and np.array_equal(first.mask, one.mask)
    P = two.L1
    assert P == max(one.ids.shape[1] - len(p.pass1_ids) + p.reuse for p in plans)
    assert np.array_equal(two.ids[:, :P], one.ids[:, :P]) and np.array_equal(two.positions[..., :P], one.positions[..., :P])
    for b, (im, plan) in enumerate(zip(imgs, plans)):
        ids = np.array([plan.pass2_ids])
        on = two.mask[b].astype(bool)
        assert two.ids[b, on].tolist() == plan.pass2_ids
        assert np.array_equal(two.positions[..., b, on], be.positions(ids, np.ones_like(ids), [im, im])[..., 0, :])


def test_next_position_is_one_past_the_largest_on_every_axis():
    pos = np.array([[[0, 1, 2, 2, 5]], [[0, 1, 3, 4, 5]], [[0, 1, 7, 2, 5]]])  # (3, 1, 5)
    assert np.array_equal(index.next_positions(pos, 0), np.full((3, 1, 1), 6))
    assert np.array_equal(index.next_positions(np.array([[0, 1, 2]]), 2), [[5]])


@pytest.mark.parametrize("fps", [2.0, 3.0])
def test_mrope_positions_of_a_video_equal_get_rope_index(fps):
    """A video span (temporal positions spaced by tokens_per_second * second_per_grid_t, truncated) beside
    images, in a left-padded batch; transformers sees the real <|video_pad|> ids and type 2."""
    from edgevr.sequence import Video

    bb = tiny_backbone("tiny-qwen2.5-vl")
    vid = bb.preprocess(Video([random_image(i, (84, 56)) for i in range(5)], fps=fps))
    img = bb.preprocess(random_image(7, (120, 90)))
    plans = [build_plan(bb, "What happens?", vid), build_plan(bb, "Who waves, and where?", img)]
    ids, mask = pad_left([p.pass2_ids for p in plans], bb.pad_id)
    video = np.zeros_like(ids, dtype=bool)
    video[0] = ids[0] == bb.image_token_id
    hf_ids = np.where(video, bb.config.video_token_id, ids)
    types = np.where(video, 2, (hf_ids == bb.image_token_id).astype(np.int64))
    ref, _ = bb.model.model.get_rope_index(
        torch.from_numpy(hf_ids), mm_token_type_ids=torch.from_numpy(types),
        image_grid_thw=torch.tensor([img.grid] * 2),
        video_grid_thw=torch.tensor([vid.grid] * 2), second_per_grid_ts=torch.tensor([vid.second_per_grid_t] * 2),
        attention_mask=torch.from_numpy(mask))
    got = bb.positions(ids, mask, [vid, vid, img, img])
    assert vid.grid[0] == 3 and np.array_equal(got, ref.numpy())
    t = got[0, 0][ids[0] == bb.image_token_id]
    interval = bb.config.vision_config.tokens_per_second * 2 / fps  # 4 or 2.67: truncated per temporal patch
    assert (np.unique(t[:vid.n_tokens]) - t.min()).tolist() == [int(j * interval) for j in range(3)]


@pytest.mark.parametrize("name", ["tiny-qwen2.5-vl", "tiny-gemma3", "tiny-llava-ov-1.5"])
def test_the_attention_spec_is_what_each_adapter_does(name):
    """Each adapter's AttentionSpec (what the manifest carries and the deploy runtime applies) gives the adapter's
    own positions, and the masks its torch attention is built from."""
    from edgevr.driver import pad_left

    bb = tiny_backbone(name)
    spec = bb.attention_spec()
    assert index.AttentionSpec.from_section(bb.attention_section()) == spec
    imgs, plans = _plans(bb, [(120, 90), (90, 60)])
    ids, mask = pad_left([p.pass2_ids for p in plans], bb.pad_id)
    spans = [im for im in imgs for _ in range(2)]
    assert np.array_equal(spec.positions(ids, mask, bb.image_token_id, [getattr(im, "grid", None) for im in spans]),
                          bb.positions(ids, mask, spans))
    full, sliding = spec.prefill_masks(ids, mask, 0, ids.shape[1], bb.image_token_id)
    assert full.shape == (2, 1, ids.shape[1], ids.shape[1]) and (sliding <= full).all()
    assert spec.bidirectional_images == (bb.kind == "gemma3") and (spec.sliding_window is not None) == spec.bidirectional_images
