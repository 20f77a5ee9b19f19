"""The fused reasoner op for torch: a pure-PyTorch reference, and ``torch.ops.edgevr.reasoner_fused``, a custom
op backed by the native kernel (edgevr._C) on CPU fp32/bf16 tensors, with a fake impl for torch.export and a
FLOP formula for FlopCounterMode. The op has no autograd formula: it is for inference, training uses the
reference (``fused_reasoner`` picks the reference whenever a gradient is needed)."""

from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.utils.flop_counter import register_flop_formula

from edgevr.kernels_np import _C, HAVE_C, HAVE_CUDA, MLP_KEYS

__all__ = ["HAVE_C", "HAVE_CUDA", "reasoner_reference", "reasoner_fused", "fused_reasoner", "can_fuse",
           "reasoner_flops"]
_FUSED_DTYPES = (torch.float32, torch.bfloat16)


def reasoner_reference(z, w1, b1, w2, b2, wp, bp, wg, bg, wu, bu, patch_token, patch_slot, patch_embeds,
                       no_mlp: bool = False) -> Tensor:
    """PyTorch eager of the fused op's math, in the inputs' dtype."""
    if no_mlp:
        r = z
    else:
        m = F.linear(F.linear(F.gelu(F.linear(z, w1, b1)), w2, b2), wp, bp)
        r = torch.sigmoid(F.linear(z, wg, bg)) * m
    u = F.linear(r, wu, bu).view(z.shape[0], -1, patch_embeds.shape[1])
    return patch_embeds + u[patch_token.long(), patch_slot.long()]


def reasoner_flops(T: int, d: int, H: int, nV: int, no_mlp: bool = False) -> int:
    """Multiply-adds counted as 2 FLOPs; H = 2d gives 2*T*(d*2d + 2d*2d + 2d*d + d*d + d*nV)."""
    return 2 * T * d * nV if no_mlp else 2 * T * (d * H + H * H + H * d + d * d + d * nV)


def _np(t: Tensor):
    t = t.detach().contiguous()
    return t.view(torch.uint16).numpy() if t.dtype == torch.bfloat16 else t.numpy()


def _native_ok(floats: list, idx: list) -> bool:
    return (HAVE_C and all(t.device.type == "cpu" for t in floats + idx)
            and floats[0].dtype in _FUSED_DTYPES and all(t.dtype == floats[0].dtype for t in floats)
            and all(t.dtype in (torch.int32, torch.int64) for t in idx))


@torch.library.custom_op("edgevr::reasoner_fused", mutates_args=())
def reasoner_fused(z: Tensor, w1: Optional[Tensor], b1: Optional[Tensor], w2: Optional[Tensor],
                   b2: Optional[Tensor], wp: Optional[Tensor], bp: Optional[Tensor], wg: Optional[Tensor],
                   bg: Optional[Tensor], wu: Tensor, bu: Tensor, patch_token: Tensor, patch_slot: Tensor,
                   patch_embeds: Tensor, no_mlp: bool = False) -> Tensor:
    mlp = [] if no_mlp else [w1, b1, w2, b2, wp, bp, wg, bg]
    floats = [z, *mlp, wu, bu, patch_embeds]
    if not _native_ok(floats, [patch_token, patch_slot]):
        return reasoner_reference(z, w1, b1, w2, b2, wp, bp, wg, bg, wu, bu, patch_token, patch_slot,
                                  patch_embeds, no_mlp)
    out = torch.empty(patch_embeds.shape, dtype=patch_embeds.dtype)
    w = [None if t is None else _np(t) for t in (w1, b1, w2, b2, wp, bp, wg, bg)] if not no_mlp else [None] * 8
    _C.reasoner_fused_out(_np(z), *w, _np(wu), _np(bu), _np(patch_token.long()), _np(patch_slot.long()),
                          _np(patch_embeds), _np(out), no_mlp=no_mlp)
    return out


@reasoner_fused.register_fake
def _(z, w1, b1, w2, b2, wp, bp, wg, bg, wu, bu, patch_token, patch_slot, patch_embeds, no_mlp=False):
    torch._check(z.dim() == 2 and patch_embeds.dim() == 2 and wu.dim() == 2, lambda: "z, wu, patch_embeds must be 2-D")
    torch._check(patch_token.shape[0] == patch_embeds.shape[0], lambda: "patch_token must have shape (P,)")
    torch._check(patch_slot.shape[0] == patch_embeds.shape[0], lambda: "patch_slot must have shape (P,)")
    return patch_embeds.new_empty(patch_embeds.shape)


@register_flop_formula(torch.ops.edgevr.reasoner_fused)
def _flops(z, w1, b1, w2, b2, wp, bp, wg, bg, wu, bu, *args, no_mlp=False, out_shape=None, **kwargs) -> int:
    if len(args) > 3:  # no_mlp passed positionally
        no_mlp = args[3]
    T, d = z
    return reasoner_flops(T, d, 0 if no_mlp else w1[0], wu[0], no_mlp)


def can_fuse(z: Tensor, patch_embeds: Tensor) -> bool:
    """Whether fused_reasoner will run the native kernel for tensors like these (when no gradient is needed)."""
    return HAVE_C and z.device.type == "cpu" and patch_embeds.device.type == "cpu" and z.dtype in _FUSED_DTYPES


def fused_reasoner(z: Tensor, weights: dict, patch_token: Tensor, patch_slot: Tensor, patch_embeds: Tensor,
                   no_mlp: bool = False) -> Tensor:
    """patch_embeds + the reasoner's hint: the native kernel for CPU fp32/bf16 inference, else the reference.
    weights: w1, b1, w2, b2, wp, bp, wg, bg, wu, bu (torch Linear layout); the MLP keys may be absent if no_mlp."""
    mlp = [None if no_mlp else weights[k] for k in MLP_KEYS]
    args = (z, *mlp, weights["wu"], weights["bu"], patch_token, patch_slot, patch_embeds)
    floats = [t for t in args[:11] if t is not None] + [patch_embeds]
    needs_grad = torch.is_grad_enabled() and any(t.requires_grad for t in floats)
    if needs_grad or not _native_ok(floats, [patch_token, patch_slot]):
        return reasoner_reference(*args, no_mlp=no_mlp)
    return torch.ops.edgevr.reasoner_fused(*args, no_mlp=no_mlp)
