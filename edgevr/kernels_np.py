"""Torch-free entry to the fused reasoner kernels, for the onnxruntime + numpy deploy runtime.

Float arrays are all float32, or all bf16 as uint16 bits (``t.view(torch.uint16).numpy()``,
``arr.view(np.uint16)`` of an ml_dtypes bfloat16 array). Indices are int32 or int64.
"""

from __future__ import annotations

from edgevr.errors import EdgevrError

try:
    from edgevr import _C
except ImportError:
    _C = None
try:
    from edgevr import _C_cuda
except ImportError:
    _C_cuda = None

HAVE_C = _C is not None
HAVE_CUDA = _C_cuda is not None
MLP_KEYS = ("w1", "b1", "w2", "b2", "wp", "bp", "wg", "bg")


def _module(device: str):
    if device == "cpu":
        if _C is None:
            raise EdgevrError("edgevr._C is not built: install edgevr with `pip install .` (needs a C++ compiler)")
        return _C
    if device == "cuda":
        if _C_cuda is None:
            raise EdgevrError("edgevr._C_cuda is not built: reinstall with `EDGEVR_CUDA=ON pip install .`")
        return _C_cuda
    raise EdgevrError(f"device {device!r}: expected 'cpu' or 'cuda'")


def reasoner_fused_np(z, weights: dict, patch_token, patch_slot, patch_embeds, no_mlp: bool = False,
                      device: str = "cpu", out=None, num_threads: int = 0):
    """patch_embeds + the reasoner's hint for tokens z, as a new (P, V) array (or written into `out`).

    z (T, d); weights: w1 (H, d), b1 (H), w2 (H, H), b2 (H), wp (d, H), bp (d), wg (d, d), bg (d),
    wu (n*V, d), bu (n*V) -- MLP weights may be absent when no_mlp; patch_token, patch_slot (P);
    patch_embeds (P, V). The number of slots per token is n = wu.shape[0] // V.
    """
    mod = _module(device)
    mlp = [None if no_mlp else weights.get(k) for k in MLP_KEYS]
    args = (z, *mlp, weights.get("wu"), weights.get("bu"), patch_token, patch_slot, patch_embeds)
    kw = {"no_mlp": no_mlp} if device == "cuda" else {"no_mlp": no_mlp, "num_threads": num_threads}
    if out is None:
        return mod.reasoner_fused(*args, **kw)
    return mod.reasoner_fused_out(*args, out, **kw)
