"""Torch-free entry to the fused reasoner kernels, for the onnxruntime + numpy deploy runtime.

Float arrays are all float32, or all bf16 as uint16 bits (``t.view(torch.uint16).numpy()``,
``arr.view(np.uint16)`` of an ml_dtypes bfloat16 array). Indices are int32 or int64. The dtype contract
(fp32 accumulation, h1/h2/g/r stored in the I/O dtype, one rounding of the output) is in csrc/reasoner.h.

Weights are checked (and on CUDA uploaded) once per reasoner with :class:`PackedReasoner`::

    pack = PackedReasoner(weights, device="cpu", no_mlp=False)
    out = pack.run(z, patch_token, patch_slot, patch_embeds, out=None, num_threads=0)

``PackedReasoner(fp32 weights, int8=True)`` (CPU) keeps the five matrices as int8 with one fp32 scale per row
(symmetric, max |w| / 127): a quarter of the bytes; z, biases and the output stay fp32.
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


def _load_blas() -> str:
    """The CPU kernel's GEMMs run in OpenBLAS from the scipy-openblas32 wheel: hand its library to edgevr._C."""
    if _C is None:
        return "edgevr._C is not built: install edgevr with `pip install .` (needs a C++ compiler)"
    try:
        import scipy_openblas32
    except ImportError:
        return "edgevr._C needs the scipy-openblas32 package (pip install scipy-openblas32)"
    import os

    lib = os.path.join(scipy_openblas32.get_lib_dir(), scipy_openblas32.get_library(fullname=True))
    return _C.load_blas(lib)


C_ERROR = _load_blas()  # "" when the CPU kernel can run, else why it cannot
HAVE_C = not C_ERROR
HAVE_CUDA = _C_cuda is not None
MLP_KEYS = ("w1", "b1", "w2", "b2", "wp", "bp", "wg", "bg")
WEIGHT_KEYS = MLP_KEYS + ("wu", "bu")
MATRIX_KEYS = ("w1", "w2", "wp", "wg", "wu")  # int8 packs: each with a row scale, in this order


def quantize_rows(w):
    """Symmetric int8 per row: (q, s) with w ~= q * s[:, None], s = max |row| / 127 (0 for an all-zero row)."""
    import numpy as np

    w = np.asarray(w, dtype=np.float32)
    s = np.abs(w).max(axis=1) / 127.0
    q = np.rint(w / np.where(s > 0, s, 1.0)[:, None])
    return np.clip(q, -127, 127).astype(np.int8), s.astype(np.float32)


def _module(device: str):
    if device == "cpu":
        if not HAVE_C:
            raise EdgevrError(C_ERROR)
        return _C
    if device == "cuda":
        if _C_cuda is None:
            raise EdgevrError("edgevr._C_cuda is not built: reinstall with `EDGEVR_CUDA=ON pip install .`")
        return _C_cuda
    raise EdgevrError(f"device {device!r}: expected 'cpu' or 'cuda'")


class PackedReasoner:
    """One reasoner's weights for the native kernel, checked once: on CPU the arrays are read in place (keep
    them unchanged while the pack lives), on CUDA they are uploaded to the device once and freed with the pack.

    weights: w1 (H, d), b1 (H), w2 (H, H), b2 (H), wp (d, H), bp (d), wg (d, d), bg (d), wu (n*V, d),
    bu (n*V) in torch Linear layout -- the MLP weights may be absent when no_mlp.
    """

    def __init__(self, weights: dict, device: str = "cpu", no_mlp: bool = False, int8: bool = False):
        if int8 and device != "cpu":
            raise EdgevrError("int8 reasoner weights run on the CPU kernel only")
        mod = _module(device)
        w = dict(weights)
        scales = None
        if int8:
            q = {k: quantize_rows(w[k]) for k in MATRIX_KEYS if w.get(k) is not None and not (no_mlp and k != "wu")}
            w.update({k: v[0] for k, v in q.items()})
            scales = tuple(q[k][1] if k in q else None for k in MATRIX_KEYS)
        mlp = [None if no_mlp else w.get(k) for k in MLP_KEYS]
        self.device, self.no_mlp = device, no_mlp  # the native pack holds the arrays it reads (int8 ones too)
        self.native = mod.ReasonerPack(*mlp, w.get("wu"), w.get("bu"), no_mlp=no_mlp, scales=scales)

    @property
    def shape(self) -> dict:
        return dict(d=self.native.d, H=self.native.H, nV=self.native.nV, bf16=self.native.bf16,
                    int8=self.native.int8)

    def run(self, z, patch_token, patch_slot, patch_embeds, out=None, num_threads: int = 0):
        """patch_embeds + the reasoner's hint for tokens z (T, d) at patches (patch_token, patch_slot) (P,),
        as a new (P, V) array, or written into `out`. n = nV // V slots per token. num_threads: CPU only
        (<= 0: all of OpenMP's)."""
        return self.native.run(z, patch_token, patch_slot, patch_embeds, out, num_threads=num_threads)


def reasoner_fused_np(z, weights, patch_token, patch_slot, patch_embeds, no_mlp: bool = False,
                      device: str = "cpu", out=None, num_threads: int = 0):
    """patch_embeds + the reasoner's hint for tokens z, as a new (P, V) array (or written into `out`).

    weights: a :class:`PackedReasoner` (checked/uploaded once; its own device and no_mlp are used), or a dict
    as PackedReasoner takes -- then the weights are checked, and on CUDA uploaded, for this call only.
    z (T, d); patch_token, patch_slot (P); patch_embeds (P, V).
    """
    if isinstance(weights, PackedReasoner):
        if weights.no_mlp != no_mlp:
            raise EdgevrError(f"reasoner_fused_np: no_mlp={no_mlp} but the pack was made with no_mlp="
                              f"{weights.no_mlp}")
        return weights.run(z, patch_token, patch_slot, patch_embeds, out=out, num_threads=num_threads)
    mod = _module(device)
    mlp = [None if no_mlp else weights.get(k) for k in MLP_KEYS]
    return mod.reasoner_fused_out(z, *mlp, weights.get("wu"), weights.get("bu"), patch_token, patch_slot,
                                  patch_embeds, out, no_mlp=no_mlp, num_threads=num_threads)
