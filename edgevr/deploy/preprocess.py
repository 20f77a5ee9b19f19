"""Image preprocessing and host-side index tensors in numpy, matching transformers' PIL image processors
(Qwen2VLImageProcessorPil, Gemma3ImageProcessorPil) and the Qwen2.5-VL vision tower's geometry exactly."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from PIL import Image

from edgevr import index
from edgevr.errors import EdgevrError


@dataclass
class Pixels:
    """One preprocessed image: the vision graph's inputs and how many LLM tokens it becomes."""

    feeds: dict  # vision-graph inputs except `hint`
    grid: tuple[int, int, int]  # (t, h, w) patch grid (Gemma: (1, P, P))
    n_tokens: int
    n_patches: int


def to_rgb_chw(image: Image.Image) -> np.ndarray:
    """transformers' convert_to_rgb (alpha composited onto white), as uint8 (3, H, W)."""
    if "A" in image.getbands() or image.info.get("transparency") is not None:
        rgba = image.convert("RGBA")
        image = Image.alpha_composite(Image.new("RGBA", rgba.size, (255, 255, 255, 255)), rgba).convert("RGB")
    else:
        image = image.convert("RGB")
    return np.moveaxis(np.array(image), -1, 0)


def resize_chw(chw: np.ndarray, height: int, width: int, resample: int) -> np.ndarray:
    img = Image.fromarray(np.moveaxis(chw, 0, -1))
    return np.moveaxis(np.array(img.resize((width, height), resample=resample)), -1, 0)


def rescale_normalize(chw: np.ndarray, factor: float, mean, std) -> np.ndarray:
    x = (chw.astype(np.float64) * factor).astype(np.float32)
    mean, std = np.asarray(mean, dtype=np.float32), np.asarray(std, dtype=np.float32)
    return ((x.T - mean) / std).T


def smart_resize(height: int, width: int, factor: int, min_pixels: int, max_pixels: int) -> tuple[int, int]:
    if max(height, width) / min(height, width) > 200:
        raise EdgevrError(f"image aspect ratio must be below 200, got {max(height, width) / min(height, width):.1f}")
    h_bar, w_bar = round(height / factor) * factor, round(width / factor) * factor
    if h_bar * w_bar > max_pixels:
        beta = math.sqrt((height * width) / max_pixels)
        h_bar = max(factor, math.floor(height / beta / factor) * factor)
        w_bar = max(factor, math.floor(width / beta / factor) * factor)
    elif h_bar * w_bar < min_pixels:
        beta = math.sqrt(min_pixels / (height * width))
        h_bar, w_bar = math.ceil(height * beta / factor) * factor, math.ceil(width * beta / factor) * factor
    return h_bar, w_bar


def patchify(x: np.ndarray, patch: int, merge: int, temporal: int) -> tuple[np.ndarray, int, int]:
    """(C, H, W) -> (gh*gw, C*temporal*patch*patch) in 2x2-merge order (processor order)."""
    c, h, w = x.shape
    gh, gw = h // patch, w // patch
    p = x.reshape(c, gh // merge, merge, patch, gw // merge, merge, patch).transpose(1, 4, 2, 5, 0, 3, 6)
    p = np.broadcast_to(p[:, :, :, :, :, None], (*p.shape[:5], temporal, *p.shape[5:]))
    return np.ascontiguousarray(p.reshape(gh * gw, c * temporal * patch * patch), dtype=np.float32), gh, gw


# --- Qwen-like vision geometry (host-computed, graph inputs) ------------------------------------------------
def vision_positions(gh: int, gw: int, merge: int) -> np.ndarray:
    """(gh*gw, 2) (row, col) per patch in merge-block order: the vision rotary embedding's position ids."""
    hpos, wpos = np.meshgrid(np.arange(gh), np.arange(gw), indexing="ij")
    shape = (gh // merge, merge, gw // merge, merge)
    hpos = hpos.reshape(shape).transpose(0, 2, 1, 3).reshape(-1)
    wpos = wpos.reshape(shape).transpose(0, 2, 1, 3).reshape(-1)
    return np.stack([hpos, wpos], -1).astype(np.int64)


def window_index(gh: int, gw: int, merge: int, window_size: int, patch: int) -> tuple[np.ndarray, np.ndarray]:
    """Qwen2.5-VL window attention for one image: merged-token order of the windows, and the window
    segment id of every patch in that order (patches of one window attend to each other only)."""
    win = window_size // merge // patch
    lh, lw = gh // merge, gw // merge
    index = np.arange(lh * lw).reshape(lh, lw)
    pad_h, pad_w = win - lh % win, win - lw % win
    nh, nw = (lh + pad_h) // win, (lw + pad_w) // win
    padded = np.pad(index, ((0, pad_h), (0, pad_w)), constant_values=-100)
    padded = padded.reshape(nh, win, nw, win).transpose(0, 2, 1, 3).reshape(nh * nw, win * win)
    counts = (padded != -100).sum(-1)
    order = padded.reshape(-1)
    order = order[order != -100]
    seg = np.repeat(np.arange(len(counts)), counts * merge * merge)  # empty windows simply get no patches
    return order.astype(np.int64), seg.astype(np.int64)


def window_layout(seg: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Padded per-window layout of the window-ordered patch sequence (seg: window_index's segment ids): the
    (n_windows, W) patch index of every slot (padding slots point at patch 0), which slots are real patches,
    and each patch's flat slot in (n_windows * W), W the largest window."""
    _, starts, counts = np.unique(seg, return_index=True, return_counts=True)
    slots = np.arange(counts.max())
    valid = slots < counts[:, None]
    gather = np.where(valid, starts[:, None] + slots, 0)
    scatter = (np.arange(len(counts))[:, None] * len(slots) + slots)[valid]
    return gather.astype(np.int64), valid, scatter.astype(np.int64)


@dataclass
class QwenProcessor:
    """Qwen2VLImageProcessorPil (also LLaVA-OneVision-1.5's), plus the vision tower's index tensors."""

    min_pixels: int
    max_pixels: int
    patch_size: int = 14
    temporal_patch_size: int = 2
    merge_size: int = 2
    resample: int = 3
    rescale_factor: float = 1 / 255
    image_mean: tuple = (0.48145466, 0.4578275, 0.40821073)
    image_std: tuple = (0.26862954, 0.26130258, 0.27577711)
    window_size: int = 0  # 0: no window attention (OneVision-1.5)

    def __call__(self, image: Image.Image) -> Pixels:
        x = to_rgb_chw(image)
        factor = self.patch_size * self.merge_size
        h, w = smart_resize(x.shape[1], x.shape[2], factor, self.min_pixels, self.max_pixels)
        x = rescale_normalize(resize_chw(x, h, w, self.resample), self.rescale_factor, self.image_mean, self.image_std)
        pv, gh, gw = patchify(x, self.patch_size, self.merge_size, self.temporal_patch_size)
        feeds = {"pixel_values": pv, "vision_pos": vision_positions(gh, gw, self.merge_size)}
        if self.window_size:
            order, seg = window_index(gh, gw, self.merge_size, self.window_size, self.patch_size)
            gather, valid, scatter = window_layout(seg)
            feeds.update(window_index=order, reverse_index=np.argsort(order, kind="stable").astype(np.int64),
                         window_gather=gather, window_valid=valid, window_scatter=scatter)
        n = gh * gw
        return Pixels(feeds, (1, gh, gw), n // self.merge_size ** 2, n)

    def patch_map(self, px: Pixels) -> tuple[np.ndarray, np.ndarray]:
        return index.merge_patch_map(px.n_patches, self.merge_size ** 2)


@dataclass
class GemmaProcessor:
    """Gemma3ImageProcessorPil without pan-and-scan: a fixed square resize."""

    size: int
    patches_side: int
    tokens_side: int
    resample: int = 2
    rescale_factor: float = 1 / 255
    image_mean: tuple = (0.5, 0.5, 0.5)
    image_std: tuple = (0.5, 0.5, 0.5)

    def __call__(self, image: Image.Image) -> Pixels:
        x = resize_chw(to_rgb_chw(image), self.size, self.size, self.resample)
        x = rescale_normalize(x, self.rescale_factor, self.image_mean, self.image_std)
        p = self.patches_side
        return Pixels({"pixel_values": np.ascontiguousarray(x[None], dtype=np.float32)}, (1, p, p),
                      self.tokens_side ** 2, p * p)

    def patch_map(self, px: Pixels) -> tuple[np.ndarray, np.ndarray]:
        return index.pool_patch_map(self.patches_side, self.tokens_side)


# the manifest's preprocess.kind: grid patches (Qwen2.5-VL, LLaVA-OneVision-1.5; M-RoPE's grids), a square (Gemma 3)
PROCESSORS = {"qwen": QwenProcessor, "gemma": GemmaProcessor}


def build_processor(cfg: dict):
    """From the artifact manifest's `preprocess` section."""
    cfg = dict(cfg)
    kind = cfg.pop("kind")
    if kind not in PROCESSORS:
        raise EdgevrError(f"unknown image processor kind {kind!r} in the artifact")
    return PROCESSORS[kind](**cfg)
