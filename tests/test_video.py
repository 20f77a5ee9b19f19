"""Video frames for Qwen2.5-VL: T frames in one span, merged in temporal patches of 2 (grid t = ceil(T/2)); each
video token's hint goes to its 2x2 patches of one temporal patch; the fast loop equals the naive reference,
which runs transformers' own video inputs (<|video_pad|>, pixel_values_videos, video_grid_thw,
second_per_grid_ts). The other backbones refuse a video in one line."""

import json

import pytest
import torch
from conftest import random_image, tiny_backbone

from edgevr.errors import EdgevrError
from edgevr.reasoner import resolve_reasoner
from edgevr.runtime import Engine
from edgevr.sequence import Video, build_plan

PROMPT = "What does the person do first, and then?"


def _video(n, seed=0, size=(84, 56), fps=2.0):
    return Video([random_image(seed + i, size) for i in range(n)], fps=fps)


def _close(a, b):
    assert a.tokens == b.tokens
    assert all((x - y).abs().max() <= 1e-4 for x, y in zip(a.logits, b.logits))


@pytest.mark.parametrize("frames", [3, 4])
def test_frames_pair_into_temporal_patches_in_the_video_processors_layout(frames):
    bb = tiny_backbone("tiny-qwen2.5-vl")
    v = _video(frames)
    vi = bb.preprocess(v)
    one = [bb.preprocess(f) for f in v.frames]  # each frame alone: its patches repeat it over the temporal patch
    _, gh, gw = one[0].grid
    n = gh * gw
    assert vi.grid == ((frames + 1) // 2, gh, gw) and vi.n_patches == vi.grid[0] * n
    assert vi.n_tokens == vi.n_patches // 4
    px = vi.tensors["pixel_values"].reshape(vi.grid[0], n, 3, 2, -1)
    for f in range(vi.grid[0] * 2):
        src = one[min(f, frames - 1)].tensors["pixel_values"].reshape(n, 3, 2, -1)[:, :, 0]
        assert torch.equal(px[f // 2, :, :, f % 2], src)  # an odd count repeats the last frame
    pt, ps = bb.patch_map(vi)
    assert torch.equal(pt, torch.arange(vi.n_patches) // 4) and torch.equal(ps, torch.arange(vi.n_patches) % 4)


def test_four_frame_video_loop_equals_naive_and_the_hint_matters():
    bb = tiny_backbone("tiny-qwen2.5-vl")
    eng = Engine(bb, resolve_reasoner("random:5", bb), keep_logits=True)
    v = _video(4, seed=3)
    loop, naive = eng.answer(v, PROMPT, "loop", max_new_tokens=5), eng.answer(v, PROMPT, "naive", max_new_tokens=5)
    _close(loop, naive)
    base = eng.answer(v, PROMPT, "baseline", max_new_tokens=5)
    assert (loop.logits[0] - base.logits[0]).abs().max() > 1e-4  # pass 2 with the re-encoded video


@pytest.mark.parametrize("ablation", ["duplicate_image", "no_original"])
def test_video_ablations_equal_naive(ablation):
    bb = tiny_backbone("tiny-qwen2.5-vl")
    r = None if ablation == "duplicate_image" else resolve_reasoner("random:2", bb)
    eng = Engine(bb, r, ablation=ablation, keep_logits=True)
    v = _video(4, seed=8, fps=3.0)  # 2/3 s per temporal patch: a non-integer temporal spacing
    _close(eng.answer(v, PROMPT, "loop", max_new_tokens=4), eng.answer(v, PROMPT, "naive", max_new_tokens=4))


def test_baseline_with_a_video_is_transformers_generate_on_the_video():
    bb = tiny_backbone("tiny-qwen2.5-vl")
    eng = Engine(bb, None, keep_logits=True)
    v = _video(4, seed=1)
    vi = bb.preprocess(v)
    plan = build_plan(bb, PROMPT, vi, baseline=True)
    ids = torch.tensor([plan.pass1_ids])
    kw = bb.hf_inputs(ids, [vi])
    assert "pixel_values_videos" in kw and int((kw["input_ids"] == bb.config.video_token_id).sum()) == vi.n_tokens
    out = bb.model.generate(**kw, max_new_tokens=4, do_sample=False)
    assert eng.answer(v, PROMPT, "baseline", max_new_tokens=4).tokens == out[0, ids.shape[1]:].tolist()


def test_cli_video(tmp_path, capsys):
    from edgevr.cli import main
    from edgevr.datasets import load_image

    v = _video(4, seed=6)
    paths = []
    for i, f in enumerate(v.frames):
        paths.append(str(tmp_path / f"f{i}.png"))
        f.save(paths[-1])
    args = ["run", "--prompt", PROMPT, "--max-new-tokens", "4", "--json"] + [a for p in paths for a in ("--video", p)]
    assert main(args + ["--model", "tiny-qwen2.5-vl"]) == 0
    got = json.loads(capsys.readouterr().out)
    eng = Engine.load("tiny-qwen2.5-vl")
    assert got["video_frames"] == 4 and got["tokens"] == eng.answer(
        Video([load_image(p) for p in paths]), PROMPT, max_new_tokens=4).tokens
    for model in ("tiny-gemma3", "tiny-llava-ov-1.5"):
        assert main(args + ["--model", model]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "takes no video input" in err[0]
    assert main(args + ["--image", paths[0]]) == 2 and "not both" in capsys.readouterr().err
    assert main(args[:-2] + ["--model", "tiny-qwen2.5-vl"]) == 0  # 3 frames: t = 2, the last repeated
    capsys.readouterr()


def test_bad_videos_are_clear_errors():
    with pytest.raises(EdgevrError, match="at least 2 frames"):
        Video([random_image(0)])
    with pytest.raises(EdgevrError, match="one size"):
        Video([random_image(0, (64, 48)), random_image(1, (48, 64))])
    bb = tiny_backbone("tiny-qwen2.5-vl")
    vi, im = bb.preprocess(_video(2)), bb.preprocess(random_image(0))
    with pytest.raises(EdgevrError, match="images or one video"):
        build_plan(bb, PROMPT, [im, vi])


def test_frame_cache_keys_a_video_by_its_frames_and_fps():
    from edgevr.framecache import FrameCache, image_digest

    v = _video(4, seed=3)
    assert image_digest(v) == image_digest(Video(list(v.frames), fps=2.0))
    assert image_digest(v) != image_digest(Video(list(v.frames), fps=3.0))
    assert image_digest(v) != image_digest(Video(list(reversed(v.frames))))
    bb = tiny_backbone("tiny-qwen2.5-vl")
    r = resolve_reasoner("random:5", bb)
    plain = Engine(bb, r, keep_logits=True).answer(v, PROMPT, "loop", max_new_tokens=4)
    cached = Engine(bb, r, keep_logits=True, frame_cache=FrameCache.from_mb(64))
    first, again = (cached.answer(v, PROMPT, "loop", max_new_tokens=4) for _ in range(2))
    _close(first, plain)
    _close(again, plain)
    assert again.cache_hit
