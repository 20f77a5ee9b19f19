"""The fused reasoner op for torch: a pure-PyTorch reference, and ``torch.ops.edgevr.reasoner_fused``, a custom
op with one native implementation per device -- CPU tensors go to edgevr._C, CUDA tensors to edgevr._C_cuda, by
data pointer (no copies, no numpy) -- a fake impl for torch.export / torch.compile that checks what the C++ host
API checks, and a FLOP formula for FlopCounterMode. The op never falls back to the reference: input it cannot
run is an error. It has no autograd formula (inference only); ``fused_reasoner`` picks the reference whenever a
gradient is needed or ``can_fuse`` says no.

On CPU the GEMMs run in OpenBLAS (the scipy-openblas32 wheel, loaded by edgevr.kernels_np) with the epilogues
(GELU, gate, unmerge, scatter-add) fused per output chunk. The op reads torch's tensors in place: the weights
are never copied (on CUDA they already live on the device); kernels_np.PackedReasoner is the numpy runtime's
way to check and (on CUDA) upload a reasoner's weights once.

Dtype contract (csrc/reasoner.h, the same on CPU and CUDA): all float tensors share one dtype, fp32 or bf16;
every GEMM accumulates in fp32 and runs its epilogue (bias, GELU, sigmoid, gate, residual add) in fp32; the
activations stored between GEMMs (h1, h2, g, r) are rounded to that dtype, as eager PyTorch does; the output is
``patch_embeds + u`` rounded once.
"""

from __future__ import annotations

from typing import Optional, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.utils.flop_counter import register_flop_formula

from edgevr.kernels_np import _C, _C_cuda, HAVE_C, HAVE_CUDA, MLP_KEYS

__all__ = ["HAVE_C", "HAVE_CUDA", "MLP_KEYS", "reasoner_reference", "reasoner_fused", "fused_reasoner", "can_fuse",
           "reasoner_flops"]
_FUSED_DTYPES = (torch.float32, torch.bfloat16)
_INDEX_DTYPES = (torch.int32, torch.int64)
_NATIVE = {"cpu": _C if HAVE_C else None, "cuda": _C_cuda}  # device type -> native module (None: cannot run)


def gated_mlp(z, w1, b1, w2, b2, wp, bp, wg, bg, no_mlp: bool = False, drop=None) -> Tensor:
    """sigmoid(W_g z) * W_p(Dropout(W_2 GELU(W_1 z))): the reasoner's token map, (T, d) -> (T, d). The one
    Python definition: the module (edgevr.reasoner, with its dropout), the op's reference and fake impl use it."""
    if no_mlp:
        return z
    h = F.linear(F.gelu(F.linear(z, w1, b1)), w2, b2)
    return torch.sigmoid(F.linear(z, wg, bg)) * F.linear(h if drop is None else drop(h), wp, bp)


def unmerge_hint(r, wu, bu, patch_token, patch_slot, V: int) -> Tensor:
    """Each patch's slot of its LLM token's unmerged vector: (T, d) -> (P, V)."""
    return F.linear(r, wu, bu).view(r.shape[0], -1, V)[patch_token.long(), patch_slot.long()]


def reasoner_reference(z, w1, b1, w2, b2, wp, bp, wg, bg, wu, bu, patch_token, patch_slot, patch_embeds,
                       no_mlp: bool = False) -> Tensor:
    """PyTorch eager of the fused op's math, in the inputs' dtype."""
    r = gated_mlp(z, w1, b1, w2, b2, wp, bp, wg, bg, no_mlp)
    return patch_embeds + unmerge_hint(r, wu, bu, patch_token, patch_slot, patch_embeds.shape[1])


def reasoner_flops(T: int, d: int, H: int, nV: int, no_mlp: bool = False) -> int:
    """Multiply-adds counted as 2 FLOPs; H = 2d gives 2*T*(d*2d + 2d*2d + 2d*d + d*d + d*nV)."""
    return 2 * T * d * nV if no_mlp else 2 * T * (d * H + H * H + H * d + d * d + d * nV)


def _fusable(floats: Sequence[Tensor], idx: Sequence[Tensor]) -> bool:
    """The one dispatch predicate: a native module is built for the tensors' (single) device, the floats share
    one kernel dtype, the indices are int32/int64 on the same device."""
    dev = floats[0].device
    return (_NATIVE.get(dev.type) is not None and floats[0].dtype in _FUSED_DTYPES
            and all(t.dtype == floats[0].dtype and t.device == dev for t in floats)
            and all(t.dtype in _INDEX_DTYPES and t.device == dev for t in idx))


def _check_args(z, w1, b1, w2, b2, wp, bp, wg, bg, wu, bu, patch_token, patch_slot, patch_embeds, no_mlp):
    """Exactly the C++ host API's checks (csrc/reasoner_api.cpp), on real or fake tensors; returns the sizes.
    Index ranges are data: checked by the CPU kernel, and by the CUDA impl before launching."""
    def shape(t, name, sym, want):
        torch._check_value(t.dim() == len(want), lambda: f"reasoner: {name} must have shape {sym}, got {tuple(t.shape)}")
        for got, w in zip(t.shape, want):
            torch._check_value(got == w, lambda: f"reasoner: {name} must have shape {sym} = {tuple(want)}, got "
                                                 f"{tuple(t.shape)}")

    def dtype_device(t, name):
        torch._check_type(t.dtype == z.dtype, lambda: f"reasoner: {name} must be {z.dtype} like z, got {t.dtype}")
        torch._check_value(t.device == z.device, lambda: f"reasoner: {name} is on {t.device}, z on {z.device}")

    # The host API's order: the weights (the pack), then the call's tensors.
    torch._check_type(z.dtype in _FUSED_DTYPES, lambda: f"reasoner: z must be float32 or bfloat16, got {z.dtype}")
    torch._check_value(wu.dim() == 2, lambda: f"reasoner: wu must have shape (n*V, d), got {tuple(wu.shape)}")
    nV, d = wu.shape
    H = 0
    named = []
    if not no_mlp:
        for k, t in zip(MLP_KEYS, (w1, b1, w2, b2, wp, bp, wg, bg)):
            torch._check_value(t is not None, lambda: f"reasoner: {k} is required (None given)")
        torch._check_value(w1.dim() == 2, lambda: "reasoner: w1 must have shape (H, d)")
        H = w1.shape[0]
        named += [("w1", w1, "(H, d)", (H, d)), ("b1", b1, "(H,)", (H,)), ("w2", w2, "(H, H)", (H, H)),
                  ("b2", b2, "(H,)", (H,)), ("wp", wp, "(d, H)", (d, H)), ("bp", bp, "(d,)", (d,)),
                  ("wg", wg, "(d, d)", (d, d)), ("bg", bg, "(d,)", (d,))]
    named += [("wu", wu, "(n*V, d)", (nV, d)), ("bu", bu, "(n*V,)", (nV,))]
    for name, t, sym, want in named:
        shape(t, name, sym, want)
        dtype_device(t, name)
    torch._check_value(z.dim() == 2, lambda: f"reasoner: z must have shape (T, d), got {tuple(z.shape)}")
    torch._check_value(patch_embeds.dim() == 2,
                       lambda: f"reasoner: patch_embeds must have shape (P, V), got {tuple(patch_embeds.shape)}")
    T, (P, V) = z.shape[0], patch_embeds.shape
    torch._check_value(V >= 1, lambda: "reasoner: V = patch_embeds.shape[1] must be >= 1")
    torch._check_value(nV % V == 0, lambda: f"reasoner: wu.shape[0] = {nV} must be a positive multiple of V = "
                                            f"patch_embeds.shape[1] = {V}")
    for name, t, sym, want in [("z", z, "(T, d)", (T, d)), ("patch_embeds", patch_embeds, "(P, V)", (P, V))]:
        shape(t, name, sym, want)
        dtype_device(t, name)
    for name, t in (("patch_token", patch_token), ("patch_slot", patch_slot)):
        torch._check_type(t.dtype in _INDEX_DTYPES, lambda: f"reasoner: {name} must be int32 or int64, got {t.dtype}")
        shape(t, name, "(P,)", (P,))
        torch._check_value(t.device == z.device, lambda: f"reasoner: {name} is on {t.device}, z on {z.device}")
    torch._check_type(patch_token.dtype == patch_slot.dtype,
                      lambda: "reasoner: patch_token and patch_slot must have the same dtype (int32 or int64)")
    return T, d, H, nV, V, P


@torch.library.custom_op("edgevr::reasoner_fused", mutates_args=())
def reasoner_fused(z: Tensor, w1: Optional[Tensor], b1: Optional[Tensor], w2: Optional[Tensor],
                   b2: Optional[Tensor], wp: Optional[Tensor], bp: Optional[Tensor], wg: Optional[Tensor],
                   bg: Optional[Tensor], wu: Tensor, bu: Tensor, patch_token: Tensor, patch_slot: Tensor,
                   patch_embeds: Tensor, no_mlp: bool = False) -> Tensor:
    raise NotImplementedError(f"edgevr::reasoner_fused has no kernel for {z.device.type} tensors (CPU needs "
                              "edgevr._C, CUDA needs edgevr._C_cuda)")


def _native(z, w1, b1, w2, b2, wp, bp, wg, bg, wu, bu, patch_token, patch_slot, patch_embeds, no_mlp=False):
    """The per-device kernel: the native module for z's device, weights and activations by address."""
    T, d, H, nV, V, P = _check_args(z, w1, b1, w2, b2, wp, bp, wg, bg, wu, bu, patch_token, patch_slot,
                                    patch_embeds, no_mlp)
    dev = z.device.type
    mod = _NATIVE.get(dev)
    if mod is None:
        raise RuntimeError(f"edgevr::reasoner_fused: {'edgevr._C' if dev == 'cpu' else 'edgevr._C_cuda'} is not "
                           "built (pip install -e . / EDGEVR_CUDA=ON pip install -e .)")
    ws = [None if no_mlp else t.contiguous() for t in (w1, b1, w2, b2, wp, bp, wg, bg)] + [wu.contiguous(),
                                                                                          bu.contiguous()]
    z, tok, slot, pe = z.contiguous(), patch_token.contiguous(), patch_slot.contiguous(), patch_embeds.contiguous()
    out = torch.empty_like(pe, memory_format=torch.contiguous_format)
    if P == 0:
        return out
    pack = mod.ReasonerPack.from_ptrs(*[0 if t is None else t.data_ptr() for t in ws], d=d, H=H, nV=nV,
                                      bf16=z.dtype == torch.bfloat16, no_mlp=no_mlp)
    ptrs = (z.data_ptr(), tok.data_ptr(), slot.data_ptr(), pe.data_ptr(), out.data_ptr())
    kw = dict(T=T, P=P, V=V, idx64=tok.dtype == torch.int64)
    if dev == "cuda":
        n = nV // V
        bad = (tok < 0) | (tok >= T) | (slot < 0) | (slot >= n)
        if bool(bad.any()):  # one host sync; the kernel itself would write NaN rows
            i = int(bad.nonzero()[0, 0])
            raise ValueError(f"reasoner: patch {i}: (patch_token, patch_slot) = ({int(tok[i])}, {int(slot[i])}) is "
                             f"out of range [0, T = {T}) x [0, n = {n})")
        pack.run_ptr(*ptrs, **kw, stream=torch.cuda.current_stream(z.device).cuda_stream)
    else:
        pack.run_ptr(*ptrs, **kw, num_threads=torch.get_num_threads())
    return out


reasoner_fused.register_kernel("cpu")(_native)
reasoner_fused.register_kernel("cuda")(_native)


@reasoner_fused.register_fake
def _(z, w1, b1, w2, b2, wp, bp, wg, bg, wu, bu, patch_token, patch_slot, patch_embeds, no_mlp=False):
    _check_args(z, w1, b1, w2, b2, wp, bp, wg, bg, wu, bu, patch_token, patch_slot, patch_embeds, no_mlp)
    return torch.empty_like(patch_embeds, memory_format=torch.contiguous_format)


@register_flop_formula(torch.ops.edgevr.reasoner_fused)
def _flops(z, w1, b1, w2, b2, wp, bp, wg, bg, wu, bu, *args, no_mlp=False, out_shape=None, **kwargs) -> int:
    if len(args) > 3:  # no_mlp passed positionally
        no_mlp = args[3]
    T, d = z
    return reasoner_flops(T, d, 0 if no_mlp else w1[0], wu[0], no_mlp)


def can_fuse(z: Tensor, patch_embeds: Tensor, weights: Optional[dict] = None) -> bool:
    """Whether fused_reasoner runs the native op for tensors like these (when no gradient is needed)."""
    floats = [z, patch_embeds] + [t for t in (weights or {}).values() if t is not None]
    return _fusable(floats, [])


def fused_reasoner(z: Tensor, weights: dict, patch_token: Tensor, patch_slot: Tensor, patch_embeds: Tensor,
                   no_mlp: bool = False) -> Tensor:
    """patch_embeds + the reasoner's hint: the native op for CPU/CUDA fp32/bf16 inference, else the reference.
    weights: w1, b1, w2, b2, wp, bp, wg, bg, wu, bu (torch Linear layout); the MLP keys may be absent if no_mlp."""
    mlp = [None if no_mlp else weights[k] for k in MLP_KEYS]
    args = [z, *mlp, weights["wu"], weights["bu"], patch_token, patch_slot, patch_embeds]
    floats = [t for t in args[:11] if t is not None] + [patch_embeds]
    needs_grad = torch.is_grad_enabled() and any(t.requires_grad for t in floats)
    if needs_grad or not _fusable(floats, [patch_token, patch_slot]):
        return reasoner_reference(*args, no_mlp=no_mlp)
    if patch_token.dtype != patch_slot.dtype:  # the op takes one index dtype
        args[11], args[12] = patch_token.long(), patch_slot.long()
    return torch.ops.edgevr.reasoner_fused(*args, no_mlp=no_mlp)
