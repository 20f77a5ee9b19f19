"""The loop's index math, once, in numpy (torch-free): which rows of the patch embeddings belong to which LLM
image token, where the image spans are, the positions (1-D and Qwen2.5-VL's M-RoPE), Gemma 3's
bidirectional-image / sliding-window masks, and the decode position step. The torch adapters and the deploy
runtime both use these; tests check them against transformers' own get_rope_index and mask builders."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from edgevr.errors import EdgevrError


# --- patches -> tokens ------------------------------------------------------------------------------------------
def merge_patch_map(n_patches: int, unit: int) -> tuple[np.ndarray, np.ndarray]:
    """Patches in merge-block order (Qwen2.5-VL, OneVision-1.5): patch p is slot p % unit of token p // unit."""
    p = np.arange(n_patches, dtype=np.int64)
    return p // unit, p % unit


def pool_patch_map(patches_side: int, tokens_side: int) -> tuple[np.ndarray, np.ndarray]:
    """Row-major patches average-pooled KxK into tokens (Gemma 3): every patch is the one slot of its token."""
    k = patches_side // tokens_side
    i, j = np.meshgrid(np.arange(patches_side), np.arange(patches_side), indexing="ij")
    tok = (i // k) * tokens_side + j // k
    return tok.reshape(-1).astype(np.int64), np.zeros(patches_side ** 2, dtype=np.int64)


# --- image spans -------------------------------------------------------------------------------------------------
def image_blocks(ids: np.ndarray, image_token: int) -> np.ndarray:
    """Per position: 0 for text, k for a token of the k-th image span (1-based), for (L,) or (B, L) ids."""
    ids = np.asarray(ids)
    is_img = ids == image_token
    prev = np.concatenate([np.zeros(is_img.shape[:-1] + (1,), dtype=bool), is_img[..., :-1]], -1)
    return np.where(is_img, np.cumsum(is_img & ~prev, -1), 0)


def span_rows(ids: np.ndarray, image_token: int, span: int = 0) -> np.ndarray:
    """Positions of the span-th image span's tokens in one sequence (L,)."""
    return np.flatnonzero(image_blocks(ids, image_token) == span + 1)


def span_end(ids: np.ndarray, image_token: int, span: int = 0) -> int:
    """One past the last token of the span-th image span."""
    return int(span_rows(ids, image_token, span)[-1]) + 1


# --- positions ---------------------------------------------------------------------------------------------------
def linear_positions(mask: np.ndarray) -> np.ndarray:
    """1-D positions of left-padded rows (B, L): real tokens count from 0, pads get 0."""
    return np.maximum(np.cumsum(mask, -1) - 1, 0).astype(np.int64)


def mrope_positions(ids: np.ndarray, mask: np.ndarray, image_token: int, grids: list, merge: int,
                    time_intervals: list | None = None) -> np.ndarray:
    """Qwen2.5-VL get_rope_index for (B, L) ids with a padding mask: (3, B, L). Text runs count up by one, an
    image run is its (t, h, w) grid offset by where it starts, the next text starts after its max; pads get 0.
    `grids` are the (t, h, w) patch grids of all image spans of the batch, row by row, in order. A video span's
    temporal index is spaced by its time interval (tokens_per_second * second_per_grid_t; 1 for an image),
    truncated to an integer as transformers does (float32 product)."""
    out = np.zeros((3,) + ids.shape, dtype=np.int64)
    intervals = iter(time_intervals if time_intervals is not None else [1] * len(grids))
    grids = iter(grids)
    for b in range(ids.shape[0]):
        keep = np.flatnonzero(mask[b])
        row = ids[b, keep]
        is_img = row == image_token
        pos_row = np.zeros((3, len(row)), dtype=np.int64)
        pos, i = 0, 0
        while i < len(row):
            j = i
            while j < len(row) and is_img[j] == is_img[i]:
                j += 1
            if not is_img[i]:
                pos_row[:, i:j] = np.arange(j - i) + pos
                pos += j - i
            else:
                t, h, w = (int(x) for x in next(grids))
                t_pos = (np.arange(t, dtype=np.float32) * np.float32(next(intervals))).astype(np.int64)
                tt, hh, ww = np.meshgrid(t_pos, np.arange(h // merge), np.arange(w // merge), indexing="ij")
                block = np.stack([tt.reshape(-1), hh.reshape(-1), ww.reshape(-1)]) + pos
                pos_row[:, i:j] = block
                pos = int(block.max()) + 1
            i = j
        out[:, b, keep] = pos_row
    return out


def next_positions(positions: np.ndarray, step: int) -> np.ndarray:
    """Position of decode step `step` (0 = the first generated token's input): one past the largest position
    so far, on every M-RoPE axis alike. positions (B, L) or (3, B, L) -> (B, 1) or (3, B, 1)."""
    last = positions[..., -1:]
    if positions.ndim == 3:
        last = np.broadcast_to(last.max(0, keepdims=True), last.shape)
    return last + 1 + step


# --- masks -------------------------------------------------------------------------------------------------------
def gemma_masks(ids: np.ndarray, mask: np.ndarray | None, q_len: int, image_token: int,
                window: int) -> tuple[np.ndarray, np.ndarray]:
    """Gemma 3's attention for the last q_len tokens of (B, L) ids: causal OR same image block, masked keys
    off (padding, or pass 1's columns outside pass 2; a masked query still sees itself, so no row is empty), and
    the sliding window for the local layers, over positions (columns a mask switches off do not count).
    Built from the whole sequence's image blocks, never a chunk's. Two bool (B, 1, q_len, L) masks."""
    B, L = ids.shape
    block = image_blocks(ids, image_token)
    q, k = np.arange(L - q_len, L), np.arange(L)
    causal = k[None, :] <= q[:, None]
    bq = block[:, L - q_len:, None]
    full = causal[None] | ((bq == block[:, None, :]) & (bq > 0))
    if mask is not None:
        full = (full & mask.astype(bool)[:, None, :]) | (k[None, :] == q[:, None])[None]
    pos = linear_positions(np.ones((B, L), dtype=np.int64) if mask is None else mask)
    sliding = full & (pos[:, L - q_len:, None] - pos[:, None, :] < window)
    return full[:, None], sliding[:, None]


def decode_masks(mask: np.ndarray, window: int | None) -> tuple[np.ndarray, np.ndarray]:
    """The row a newly generated (text) token attends with, for (B, L) masks that already include it: every
    key of the pass (causal is implied: it is the last position), and the sliding window's last `window`
    positions. Equal to gemma_masks(..., q_len=1) for a text query, at O(L) instead of O(L^2)."""
    full = mask.astype(bool)[:, None, None, :]
    if window is None:
        return full, full
    pos = linear_positions(mask)
    return full, full & (pos[:, -1:] - pos < window)[:, None, None, :]


def causal_mask(start: int, q_len: int, total: int, mask: np.ndarray | None = None) -> np.ndarray:
    """(1, 1, q_len, total), or (B, 1, q_len, total) with the keys a (B, total) mask switches off: query start+i
    sees keys 0..start+i (and always itself)."""
    q = np.arange(start, start + q_len)[:, None]
    causal = (np.arange(total)[None, :] <= q)[None, None]
    if mask is None:
        return causal
    return (causal & mask.astype(bool)[:, None, None, :]) | (np.arange(total)[None, :] == q)[None, None]


# --- a backbone's attention, as both runtimes apply it --------------------------------------------------------------
@dataclass(frozen=True)
class AttentionSpec:
    """How a backbone's LLM places its tokens and whom they attend: each torch adapter makes one
    (Backbone.attention_spec), the manifest's backbone section carries its fields, and the deploy runtime builds
    its positions and masks from it (the torch runtime lets transformers build them, checked equal in tests)."""

    mrope: bool = False  # Qwen2.5-VL's 3-axis positions over image grids (else 1-D positions)
    bidirectional_images: bool = False  # an image's tokens see their whole image block (Gemma 3)
    sliding_window: int | None = None  # the local layers' window, in positions (Gemma 3)
    merge_size: int = 1  # patches per LLM token side (M-RoPE's grid step)

    @classmethod
    def from_section(cls, section: dict) -> "AttentionSpec":
        return cls(**{f.name: section[f.name] for f in fields(cls)})

    def section(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def positions(self, ids: np.ndarray, mask: np.ndarray, image_token: int, grids: list) -> np.ndarray:
        if self.mrope:
            return mrope_positions(ids, mask, image_token, grids, self.merge_size)
        return linear_positions(mask)

    def prefill_masks(self, ids: np.ndarray, mask: np.ndarray, start: int, stop: int,
                      image_token: int) -> tuple[np.ndarray, np.ndarray]:
        """(full, sliding) bool masks of columns [start, stop) over keys [0, stop)."""
        if self.bidirectional_images:
            return gemma_masks(ids[:, :stop], mask[:, :stop], stop - start, image_token, self.sliding_window or stop)
        m = mask[:, :stop]
        return (causal_mask(start, stop - start, stop, None if m.all() else m),) * 2

    def decode_masks(self, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return decode_masks(mask, self.sliding_window)


def check_vocab(lo: int, hi: int, vocab: int) -> None:
    """Token ids with min lo and max hi index a table of `vocab` rows (both backends' embedding lookup)."""
    if lo < 0 or hi >= vocab:
        raise EdgevrError(f"token id outside the vocabulary (0..{vocab - 1})")
