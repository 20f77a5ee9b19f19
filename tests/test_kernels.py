"""The native reasoner kernels (edgevr._C, edgevr._C_cuda) against an fp64 PyTorch reference, their argument
checks, the packed weights, and the torch custom op: per-device kernels by address, its fake impl (which checks
what the C++ host API checks), torch.compile/export, and its FLOP formula."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from edgevr import kernels, kernels_np
from edgevr.errors import EdgevrError

ROOT = Path(__file__).resolve().parents[1]
KEYS = ("w1", "b1", "w2", "b2", "wp", "bp", "wg", "bg", "wu", "bu")


def test_native_module_is_built():
    assert kernels.HAVE_C, f"edgevr._C cannot run: {kernels_np.C_ERROR}"
    assert "OpenBLAS" in kernels_np._C.blas_config()


def patch_map(gh, gw, layout):
    """(patch_token, patch_slot) for a gh x gw token grid: 'merge2x2' = one token per 2x2 patch group
    (Qwen2.5-VL, n=4), 'replicate4x4' = one token's row on 16 patches (Gemma 3, n=1), 'random' = n=4 shuffled."""
    if layout == "merge2x2":
        py, px = np.meshgrid(np.arange(2 * gh), np.arange(2 * gw), indexing="ij")
        tok, slot = (py // 2) * gw + px // 2, (py % 2) * 2 + px % 2
    elif layout == "replicate4x4":
        py, px = np.meshgrid(np.arange(4 * gh), np.arange(4 * gw), indexing="ij")
        tok, slot = (py // 4) * gw + px // 4, np.zeros_like(py)
    else:
        rng = np.random.default_rng()
        n = gh * gw * 4
        tok, slot = rng.integers(0, gh * gw, n), rng.integers(0, 4, n)
    return torch.from_numpy(tok.ravel().copy()), torch.from_numpy(slot.ravel().copy())


def make_case(gh, gw, d, V, layout="merge2x2", H=None, dtype=torch.float32, seed=None):
    """Fresh random inputs at nn.Linear-like scale; returns (args, n)."""
    g = torch.Generator().manual_seed(int(seed if seed is not None else torch.randint(0, 2**31, ()).item()))
    H = H or 2 * d
    n = 1 if layout == "replicate4x4" else 4
    T = gh * gw

    def lin(o, i):
        return ((torch.rand(o, i, generator=g) * 2 - 1) * i**-0.5, (torch.rand(o, generator=g) * 2 - 1) * i**-0.5)

    (w1, b1), (w2, b2), (wp, bp), (wg, bg), (wu, bu) = lin(H, d), lin(H, H), lin(d, H), lin(d, d), lin(n * V, d)
    tok, slot = patch_map(gh, gw, layout)
    z = torch.randn(T, d, generator=g)
    pe = 0.05 * torch.randn(tok.shape[0], V, generator=g)  # small next to the hint: errors in the hint show
    args = [z, w1, b1, w2, b2, wp, bp, wg, bg, wu, bu, tok, slot, pe]
    return [a.to(dtype) if a.is_floating_point() else a for a in args], n


def ref64(args, no_mlp):
    return kernels.reasoner_reference(*[a.double() if a.is_floating_point() else a for a in args], no_mlp=no_mlp)


def max_err(a, b):
    return (a.double() - b.double()).abs().max().item()


def to_np(t):
    """A tensor's numpy view; bf16 as its uint16 bits."""
    t = t.detach().contiguous()
    return t.view(torch.uint16).numpy() if t.dtype == torch.bfloat16 else t.numpy()


def np_args(args):
    return [to_np(a) for a in args]


def run_np(args, no_mlp, **kw):
    z, *w, tok, slot, pe = np_args(args)
    weights = dict(zip(KEYS, w))
    out = np.full_like(pe, np.nan if pe.dtype == np.float32 else 0x7FC0)  # poisoned: NaN in fp32 and bf16
    res = kernels_np.reasoner_fused_np(z, weights, tok, slot, pe, no_mlp=no_mlp, out=out, **kw)
    assert res is out
    if pe.dtype == np.uint16:
        return torch.from_numpy(out).view(torch.bfloat16)
    return torch.from_numpy(out)


CASES = [  # gh, gw, d, V, layout, H, no_mlp
    (5, 7, 64, 48, "merge2x2", None, False),  # T = 35: not a multiple of the 8-row tile
    (3, 3, 40, 24, "replicate4x4", None, False),  # Gemma-like, n = 1, 16 patches per token
    (4, 9, 72, 40, "random", None, False),
    (6, 5, 96, 80, "merge2x2", None, True),  # no_mlp
    (1, 3, 33, 17, "replicate4x4", 50, False),  # odd sizes everywhere, hidden width != 2d
    (13, 23, 128, 64, "merge2x2", None, False),  # T = 299 as in the 7B benchmark
]


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
@pytest.mark.parametrize("case", CASES, ids=[f"{c[4]}-d{c[2]}-T{c[0] * c[1]}{'-nomlp' if c[6] else ''}" for c in CASES])
def test_parity_vs_fp64(case, dtype):
    gh, gw, d, V, layout, H, no_mlp = case
    for _ in range(2):  # fresh inputs each check
        args, _ = make_case(gh, gw, d, V, layout, H, dtype)
        want = ref64(args, no_mlp)
        torch_err = max_err(kernels.reasoner_reference(*args, no_mlp=no_mlp), want)
        ulp = torch.finfo(dtype).eps * want.abs().max().item()  # floor: 2 ulps of the largest output
        bound = 2 * max(torch_err, 2 * ulp)
        got = run_np(args, no_mlp)
        assert not torch.isnan(got).any(), "unwritten output elements"
        assert max_err(got, want) <= bound, (max_err(got, want), torch_err)
        op = torch.ops.edgevr.reasoner_fused(*args, no_mlp=no_mlp)
        assert op.dtype == dtype and max_err(op, want) <= bound


def test_quantize_rows_is_symmetric_per_row():
    w = np.array([[0.5, -1.0, 0.25], [0.0, 0.0, 0.0], [3.0, 1.0, -2.0]], dtype=np.float32)
    q, s = kernels_np.quantize_rows(w)
    assert q.dtype == np.int8 and s.dtype == np.float32 and q.shape == w.shape
    np.testing.assert_allclose(s, [1 / 127, 0.0, 3 / 127], rtol=1e-6)  # an all-zero row gets scale 0
    assert np.abs(q).max() == 127 and (q[1] == 0).all()
    assert np.abs(q * s[:, None] - w).max() <= s.max() / 2 + 1e-7  # round to nearest


@pytest.mark.parametrize("case", CASES, ids=[f"{c[4]}-d{c[2]}-T{c[0] * c[1]}{'-nomlp' if c[6] else ''}" for c in CASES])
def test_int8_weights_equal_fp64_on_the_dequantised_weights(case):
    """int8 matrices times their row scales, everything else fp32: within the fp32 bound of the fp64 reference run
    on the dequantised weights; against the fp32 weights the error is the quantisation's (reported by
    benchmarks/bench_kernels.py), a few percent of the hint here."""
    gh, gw, d, V, layout, H, no_mlp = case
    args, _ = make_case(gh, gw, d, V, layout, H, seed=3)
    z, *w, tok, slot, pe = np_args(args)
    weights = dict(zip(KEYS, w))
    pack = kernels_np.PackedReasoner(weights, no_mlp=no_mlp, int8=True)
    assert pack.shape["int8"]
    got = torch.from_numpy(pack.run(z, tok, slot, pe))
    deq = dict(weights)
    for k in kernels_np.MATRIX_KEYS:
        q, s = kernels_np.quantize_rows(weights[k])
        deq[k] = q.astype(np.float32) * s[:, None]
    dargs = [args[0]] + [torch.from_numpy(deq[k]) for k in KEYS] + args[-3:]
    want = ref64(dargs, no_mlp)
    torch_err = max_err(kernels.reasoner_reference(*dargs, no_mlp=no_mlp), want)
    bound = 2 * max(torch_err, 2 * torch.finfo(torch.float32).eps * want.abs().max().item())
    assert max_err(got, want) <= bound, (max_err(got, want), torch_err)
    fp32 = ref64(args, no_mlp)
    hint = (fp32 - args[-1].double()).abs().max().item()
    assert 0 < max_err(got, fp32) < 0.05 * hint  # quantised: not the fp32 answer, but close to it


def test_int8_pack_refusals():
    args, _ = make_case(2, 2, 16, 8, seed=1)
    z, *w, tok, slot, pe = np_args(args)
    weights = dict(zip(KEYS, w))
    q = {k: kernels_np.quantize_rows(weights[k]) for k in kernels_np.MATRIX_KEYS}
    i8 = {**weights, **{k: v[0] for k, v in q.items()}}
    scales = tuple(q[k][1] for k in kernels_np.MATRIX_KEYS)
    mlp = [i8[k] for k in kernels_np.MLP_KEYS]
    Pack = kernels_np._C.ReasonerPack
    with pytest.raises(ValueError, match="int8 weights need scales"):
        Pack(*mlp, i8["wu"], i8["bu"])
    with pytest.raises(ValueError, match="scales are for int8 weights only"):
        Pack(*[weights[k] for k in kernels_np.MLP_KEYS], weights["wu"], weights["bu"], scales=scales)
    with pytest.raises(ValueError, match=r"su must have shape \(n\*V,\)"):
        Pack(*mlp, i8["wu"], i8["bu"], scales=scales[:4] + (scales[4][:-1],))
    with pytest.raises(ValueError, match=r"s2\[0\] must be finite and >= 0"):
        Pack(*mlp, i8["wu"], i8["bu"], scales=(scales[0], np.full_like(scales[1], np.nan)) + scales[2:])
    with pytest.raises(TypeError, match="w2 must be int8 like wu"):
        Pack(*[weights["w2"] if k == "w2" else i8[k] for k in kernels_np.MLP_KEYS], i8["wu"], i8["bu"], scales=scales)
    with pytest.raises(TypeError, match="b1 must be float32 like the I/O of an int8-weight pack, got int8"):
        Pack(*[i8["w1"], i8["w1"][:, 0].copy()] + mlp[2:], i8["wu"], i8["bu"], scales=scales)
    pack = Pack(*mlp, i8["wu"], i8["bu"], scales=scales)
    with pytest.raises(TypeError, match="z must be float32 like the I/O of an int8-weight pack"):
        pack.run(z.astype(np.float64), tok, slot, pe)
    with pytest.raises(EdgevrError, match="int8 reasoner weights run on the CPU kernel only"):
        kernels_np.PackedReasoner(weights, device="cuda", int8=True)


def test_int32_indices_and_threads_are_deterministic():
    args, _ = make_case(4, 5, 48, 32)
    base = run_np(args, False)
    args32 = args[:11] + [args[11].int(), args[12].int(), args[13]]
    assert torch.equal(run_np(args32, False), base)
    for nt in (1, 2, 3):
        assert torch.equal(run_np(args, False, num_threads=nt), base)


def test_out_may_alias_patch_embeds():
    args, _ = make_case(3, 4, 32, 16)
    want = ref64(args, False)
    z, *w, tok, slot, pe = np_args(args)
    pe = pe.copy()
    kernels_np._C.reasoner_fused_out(z, *w, tok, slot, pe, pe)
    assert max_err(torch.from_numpy(pe), want) < 1e-4


def test_no_mlp_needs_no_mlp_weights():
    args, _ = make_case(2, 3, 16, 8)
    z, *w, tok, slot, pe = np_args(args)
    out = kernels_np.reasoner_fused_np(z, {"wu": w[8], "bu": w[9]}, tok, slot, pe, no_mlp=True)
    assert max_err(torch.from_numpy(out), ref64(args, True)) < 1e-4


def _mutations(T, d, n, V):
    """(argument index or name, replacement maker, error type, message fragment)."""
    f32, bad = np.float32, lambda a: np.ascontiguousarray(a[..., :-1])
    return [
        (0, lambda a: a.reshape(-1), ValueError, "z must have shape"),
        (1, bad, ValueError, "w1 must have shape"),
        (2, lambda a: a.astype(np.float64), TypeError, "b1 must be float32"),
        (3, lambda a: np.asfortranarray(a), ValueError, "w2 must be C-contiguous"),
        (4, lambda a: np.zeros(len(a) + 1, f32), ValueError, "b2 must have shape"),
        (5, bad, ValueError, "wp must have shape"),
        (6, lambda a: a.astype(np.float16), TypeError, "bp must be float32"),
        (7, lambda a: a[:, ::2], ValueError, "wg must have shape"),
        (8, lambda a: None, ValueError, "bg is required"),
        (9, lambda a: np.zeros((a.shape[0] + 1, a.shape[1]), f32), ValueError, "bu must have shape (n*V,)"),
        (9, lambda a: a.view(np.uint16)[:, ::2].copy(), TypeError, "wu must be float32"),
        (10, lambda a: a[::-1], ValueError, "bu must be C-contiguous"),
        (11, lambda a: np.where(np.arange(len(a)) == 3, T, a), ValueError, "patch_token[3] = %d is out of range" % T),
        (11, lambda a: a.astype(np.float32), TypeError, "patch_token must be int32 or int64"),
        (12, lambda a: np.where(np.arange(len(a)) == 0, -1, a), ValueError, "patch_slot[0] = -1"),
        (12, lambda a: a[:-1].copy(), ValueError, "patch_slot must have shape (P,)"),
        (12, lambda a: a.astype(np.int32), TypeError, "same dtype"),
        (13, lambda a: a.astype(np.uint16), TypeError, "patch_embeds must be float32"),
        ("out", lambda a: np.zeros((a.shape[0], a.shape[1] + 1), f32), ValueError, "out must have shape"),
        ("out", lambda a: np.broadcast_to(np.zeros(a.shape[1], f32), a.shape), ValueError, "out must be"),
        (0, lambda a: torch.from_numpy(a), TypeError, "z"),
    ]


@pytest.mark.parametrize("i", range(21))
def test_argument_checks(i):
    args, n = make_case(3, 4, 16, 8)
    arrs = np_args(args)
    T, d, V = arrs[0].shape[0], arrs[0].shape[1], arrs[13].shape[1]
    where, mutate, err, msg = _mutations(T, d, n, V)[i]
    out = np.zeros_like(arrs[13])
    if where == "out":
        out = mutate(out)
    else:
        arrs[where] = mutate(arrs[where])
    with pytest.raises(err) as e:
        kernels_np._C.reasoner_fused_out(*arrs, out)
    assert msg in str(e.value)


def test_wu_rows_must_be_a_multiple_of_v():
    args, n = make_case(3, 4, 16, 8)
    arrs = np_args(args)
    arrs[9], arrs[10] = np.zeros((n * 8 + 1, 16), np.float32), np.zeros(n * 8 + 1, np.float32)
    with pytest.raises(ValueError, match="multiple of V"):
        kernels_np._C.reasoner_fused(*arrs)


def test_bf16_arrays_must_all_be_bf16():
    args, _ = make_case(2, 2, 16, 8, dtype=torch.bfloat16)
    arrs = np_args(args)
    arrs[1] = arrs[1].view(np.int16).astype(np.float32)
    with pytest.raises(TypeError, match="w1 must be bf16"):
        kernels_np._C.reasoner_fused(*arrs)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
def test_packed_reasoner_is_made_once_and_reused(dtype, monkeypatch):
    made = []
    native = kernels_np._C.ReasonerPack

    def counting(*a, **kw):
        made.append(1)
        return native(*a, **kw)

    monkeypatch.setattr(kernels_np._C, "ReasonerPack", counting)
    args, _ = make_case(4, 5, 48, 32, dtype=dtype)
    z, *w, tok, slot, pe = np_args(args)
    weights = dict(zip(KEYS, w))
    pack = kernels_np.PackedReasoner(weights)
    assert made == [1] and pack.shape == dict(d=48, H=96, nV=128, bf16=dtype == torch.bfloat16, int8=False)
    first = pack.run(z, tok, slot, pe)
    second = kernels_np.reasoner_fused_np(z, pack, tok, slot, pe, num_threads=1)
    assert made == [1], "the pack must be reused, not rebuilt per call"
    assert np.array_equal(first, second)
    assert np.array_equal(first, kernels_np.reasoner_fused_np(z, weights, tok, slot, pe))  # dict path: same result
    out = np.zeros_like(pe)
    assert pack.run(z, tok, slot, pe, out) is out and np.array_equal(out, first)
    with pytest.raises(EdgevrError, match="no_mlp"):
        kernels_np.reasoner_fused_np(z, pack, tok, slot, pe, no_mlp=True)
    with pytest.raises(TypeError, match="z must be"):  # the call's dtype must be the pack's
        pack.run(z.view(np.uint16)[:, ::2].copy() if dtype == torch.float32 else z.astype(np.float32), tok, slot, pe)


def test_reasoner_weights_are_cached_until_they_change():
    from edgevr.reasoner import ReasonerConfig, VisualReasoner

    r = VisualReasoner(ReasonerConfig("qwen2_5_vl", 16, 8, 4)).randomize(0).eval()
    a, b = r.weights(), r.weights()
    assert all(a[k] is b[k] for k in a) and a["w1"].data_ptr() == r.w1.weight.data_ptr()
    with torch.no_grad():
        r.w1.weight.add_(1.0)  # an in-place update (as an optimizer step) moves the version counter
    c = r.weights()
    assert c["w1"] is not a["w1"] and torch.equal(c["w1"], r.w1.weight)
    z, pe = torch.randn(6, 16), torch.randn(24, 8)
    tok, slot = torch.arange(6).repeat_interleave(4), torch.arange(4).repeat(6)
    with torch.no_grad():
        fused = r.add_hint(z, pe, tok, slot)
        want = pe + r.hint(z, tok, slot)
    assert max_err(fused, want) < 1e-5


def test_custom_op_opcheck_and_export():
    args, _ = make_case(3, 5, 24, 16)
    torch.library.opcheck(torch.ops.edgevr.reasoner_fused.default, tuple(args), {"no_mlp": False})
    torch.library.opcheck(torch.ops.edgevr.reasoner_fused.default, tuple(args), {"no_mlp": True})

    class M(torch.nn.Module):
        def forward(self, *a):
            return torch.ops.edgevr.reasoner_fused(*a)

    ep = torch.export.export(M(), tuple(args))
    assert "edgevr.reasoner_fused" in str(ep.graph)
    assert torch.equal(ep.module()(*args), M()(*args))


@pytest.mark.parametrize("no_mlp", [False, True])
def test_flop_counter_uses_the_formula(no_mlp):
    args, n = make_case(3, 5, 24, 16)
    T, d, V = 15, 24, 16
    with FlopCounterMode(display=False) as fc:
        torch.ops.edgevr.reasoner_fused(*args, no_mlp=no_mlp)
    H = 2 * d
    want = 2 * T * d * n * V if no_mlp else 2 * T * (d * H + H * H + H * d + d * d + d * n * V)
    assert fc.get_total_flops() == want == kernels.reasoner_flops(T, d, H, n * V, no_mlp)


def test_fused_reasoner_dispatch():
    args, _ = make_case(2, 3, 16, 8)
    weights = dict(zip(KEYS, args[1:11]))
    z, tok, slot, pe = args[0], args[11], args[12], args[13]
    fused = kernels.fused_reasoner(z, weights, tok, slot, pe)
    assert max_err(fused, ref64(args, False)) < 1e-4
    assert torch.equal(kernels.fused_reasoner(z, weights, tok.int(), slot, pe), fused)  # mixed index dtypes
    z.requires_grad_(True)  # a gradient is needed: the reference runs
    out = kernels.fused_reasoner(z, weights, tok, slot, pe)
    out.sum().backward()
    assert z.grad is not None and max_err(out.detach(), fused) < 1e-4
    assert kernels.can_fuse(z.detach(), pe, weights) and not kernels.can_fuse(z.detach().double(), pe)
    assert not kernels.can_fuse(z.detach(), pe, {**weights, "w1": weights["w1"].bfloat16()})
    w64 = {k: v.double() for k, v in weights.items()}  # fp64: not a kernel dtype, the reference runs
    out64 = kernels.fused_reasoner(z.detach().double(), w64, tok, slot, pe.double())
    assert out64.dtype == torch.float64 and max_err(out64, fused) < 1e-4


def test_op_never_falls_back_to_the_reference():
    args, _ = make_case(2, 3, 16, 8)
    with pytest.raises(TypeError, match="z must be float32 or bfloat16"):
        torch.ops.edgevr.reasoner_fused(*[a.double() if a.is_floating_point() else a for a in args])
    bad = list(args)
    bad[11] = bad[11].clone()
    bad[11][2] = 6  # T = 6 tokens
    with pytest.raises(ValueError, match=r"patch_token\[2\] = 6 is out of range"):  # the C++ range check
        torch.ops.edgevr.reasoner_fused(*bad)
    strided = list(args)
    strided[3] = args[3].t().contiguous().t()  # not contiguous: the op makes it so, same numbers
    assert torch.equal(torch.ops.edgevr.reasoner_fused(*strided), torch.ops.edgevr.reasoner_fused(*args))


def _op_mutations(n, V):
    """Bad arguments the fake impl and the C++ host API must both refuse: (index, replacement, error, C++ text)."""
    return [
        (9, lambda a: torch.zeros(a.shape[0] + 1, a.shape[1]), ValueError, "bu must have shape"),  # bu is (nV,)
        (1, lambda a: a[:, :-1].contiguous(), ValueError, "w1 must have shape"),
        (3, lambda a: a.bfloat16(), TypeError, "w2 must be"),
        (6, lambda a: torch.zeros(len(a) + 1), ValueError, "bp must have shape"),
        (13, lambda a: a[:, :-1].contiguous(), ValueError, "multiple of V"),  # V - 1 does not divide n*V
        (12, lambda a: a.int(), TypeError, "same dtype"),
        (11, lambda a: a[:-1].contiguous(), ValueError, "patch_token must have shape"),
        (11, lambda a: a.float(), TypeError, "patch_token must be int32 or int64"),
        (0, lambda a: a[:, :-1].contiguous(), ValueError, "z must have shape"),
        (0, lambda a: a.half(), TypeError, "z must be"),
    ]


@pytest.mark.parametrize("i", range(10))
def test_fake_impl_checks_what_the_host_api_checks(i):
    from torch._subclasses.fake_tensor import FakeTensorMode

    args, n = make_case(3, 4, 16, 8)
    where, mutate, err, msg = _op_mutations(n, 8)[i]
    args[where] = mutate(args[where])
    with pytest.raises(err, match=msg):  # the C++ host API
        kernels_np._C.reasoner_fused(*np_args(args))
    with FakeTensorMode() as mode:
        fake = [mode.from_tensor(a) for a in args]
        with pytest.raises(err, match=msg):
            torch.ops.edgevr.reasoner_fused(*fake)
    with pytest.raises(err, match=msg):  # the real op: the same checks run before the kernel
        torch.ops.edgevr.reasoner_fused(*args)


def test_op_under_torch_compile_with_dynamic_shapes():
    f = torch.compile(lambda *a: torch.ops.edgevr.reasoner_fused(*a) * 1.0, backend="aot_eager", fullgraph=True,
                      dynamic=True)
    for gh, gw in [(3, 5), (4, 6)]:
        args, _ = make_case(gh, gw, 24, 16)
        assert torch.equal(f(*args), torch.ops.edgevr.reasoner_fused(*args))


def test_kernels_np_imports_without_torch():
    code = r"""
import sys
class NoTorch:
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            raise ImportError("torch is blocked in this test")
sys.meta_path.insert(0, NoTorch())
import numpy as np
from edgevr import kernels_np
assert kernels_np.HAVE_C
rng = np.random.default_rng()
T, d, n, V = 3, 8, 4, 5
z, wu, bu = (rng.standard_normal(s).astype(np.float32) for s in [(T, d), (n * V, d), (n * V,)])
tok, slot = np.repeat(np.arange(T), n), np.tile(np.arange(n), T)
pe = rng.standard_normal((T * n, V)).astype(np.float32)
out = kernels_np.reasoner_fused_np(z, {"wu": wu, "bu": bu}, tok, slot, pe, no_mlp=True)
want = pe + (z.astype(np.float64) @ wu.T + bu).reshape(T, n, V)[tok, slot]
assert np.abs(out - want).max() < 1e-4
assert not any(m == "torch" or m.startswith("torch.") for m in sys.modules)
print("ok")
"""
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr


def test_missing_openblas_is_one_clear_error():
    code = r"""
import sys
class NoBlas:
    def find_spec(self, name, path=None, target=None):
        if name == "scipy_openblas32":
            raise ImportError("blocked in this test")
sys.meta_path.insert(0, NoBlas())
import numpy as np
from edgevr import kernels_np
from edgevr.errors import EdgevrError
assert not kernels_np.HAVE_C and "scipy-openblas32" in kernels_np.C_ERROR
try:
    kernels_np.reasoner_fused_np(np.zeros((1, 4), np.float32), {}, np.zeros(1, int), np.zeros(1, int),
                                 np.zeros((1, 4), np.float32), no_mlp=True)
except EdgevrError as e:
    print(e)
"""
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "pip install scipy-openblas32" in r.stdout, r.stderr


def test_cuda_module():
    args, _ = make_case(3, 4, 32, 16)
    z, *w, tok, slot, pe = np_args(args)
    weights = dict(zip(KEYS, w))
    if not kernels.HAVE_CUDA:
        assert kernels_np._C_cuda is None
        with pytest.raises(EdgevrError, match="EDGEVR_CUDA=ON"):
            kernels_np.reasoner_fused_np(z, weights, tok, slot, pe, device="cuda")
        with pytest.raises(EdgevrError, match="EDGEVR_CUDA=ON"):
            kernels_np.PackedReasoner(weights, device="cuda")
        return
    cuda = kernels_np._C_cuda
    assert cuda.MODULE == "edgevr._C_cuda"
    if cuda.device_count() == 0:  # built, but no GPU here: one clean error, not a crash
        with pytest.raises(RuntimeError, match="no CUDA device"):
            kernels_np.reasoner_fused_np(z, weights, tok, slot, pe, device="cuda")
        with pytest.raises(RuntimeError, match="no CUDA device"):
            kernels_np.PackedReasoner(weights, device="cuda")
        pack = cuda.ReasonerPack.from_ptrs(*range(1, 11), d=32, H=64, nV=64, bf16=False)  # borrows, no upload
        with pytest.raises(RuntimeError, match="no CUDA device"):
            pack.run_ptr(1, 2, 3, 4, 5, T=12, P=48, V=16, idx64=True)
        with pytest.raises(ValueError, match="patch_token"):  # the host checks still run first
            cuda.reasoner_fused(z, *w, tok + 100, slot, pe)
        with pytest.raises(ValueError, match="multiple of V"):
            pack.run_ptr(1, 2, 3, 4, 5, T=12, P=48, V=15, idx64=True)
        return
    for dtype in (torch.float32, torch.bfloat16):  # a GPU: the same contract and bound as the CPU kernel
        args, _ = make_case(13, 23, 128, 64, dtype=dtype)
        want = ref64(args, False)
        bound = 2 * max(max_err(kernels.reasoner_reference(*args), want),
                        2 * torch.finfo(dtype).eps * want.abs().max().item())
        z, *w, tok, slot, pe = np_args(args)
        pack = kernels_np.PackedReasoner(dict(zip(KEYS, w)), device="cuda")
        got = pack.run(z, tok, slot, pe)
        got = torch.from_numpy(got).view(torch.bfloat16) if dtype == torch.bfloat16 else torch.from_numpy(got)
        assert max_err(got, want) <= bound
        assert np.array_equal(pack.run(z, tok, slot, pe), to_np(got))  # the uploaded weights are reused
