"""The hand-fused decode kernel itself (edgevr._C.DecodePack, csrc/decode.h) against a float64 numpy reference of
the same math, over random shapes (hypothesis): widths that are and are not multiples of the vector width, GQA
groups, batches with masked keys, qk norms, Gemma's sandwich norms, both activations, sliding layers with their own
rope, biases or none, caches with spare capacity. It writes column n of every K/V buffer and nothing else."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from edgevr.kernels_np import _C


def rms(x, w, eps):
    return x / np.sqrt((x * x).mean(-1, keepdims=True) + eps) * w


def rope(x, cos, sin):
    h = x.shape[-1] // 2
    return x * cos + np.concatenate([-x[..., h:], x[..., :h]], -1) * sin


def act(x, kind):
    if kind == "silu":
        return x / (1 + np.exp(-x))
    return 0.5 * x * (1 + np.tanh(np.sqrt(2 / np.pi) * (x + 0.044715 * x ** 3)))


def reference(cfg, layers, final, head, x, K, V, n, cos, sin, masks):
    """One token per row through every layer in float64; returns logits and the new K/V columns."""
    B, H, Hkv, D, eps = x.shape[0], cfg["H"], cfg["Hkv"], cfg["D"], cfg["eps"]
    G, h, new = H // Hkv, x.astype(np.float64), []
    for ly, k_all, v_all in zip(layers, K, V):
        w = {k: v.astype(np.float64) for k, v in ly["w"].items()}
        c, s = cos[int(ly["sliding"])], sin[int(ly["sliding"])]
        m = masks[int(ly["sliding"])]
        t = rms(h, w["attn_in"], eps)
        q = (t @ w["wq"].T + w.get("bq", 0)).reshape(B, H, D)
        k = (t @ w["wk"].T + w.get("bk", 0)).reshape(B, Hkv, D)
        v = (t @ w["wv"].T + w.get("bv", 0)).reshape(B, Hkv, D)
        if "q_norm" in w:
            q, k = rms(q, w["q_norm"], eps), rms(k, w["k_norm"], eps)
        q, k = rope(q, c[:, None], s[:, None]), rope(k, c[:, None], s[:, None])
        keys = np.concatenate([k_all[:, :, :n].astype(np.float64), k[:, :, None]], 2)
        vals = np.concatenate([v_all[:, :, :n].astype(np.float64), v[:, :, None]], 2)
        new.append((k, v))
        out = np.zeros((B, H, D))
        for b in range(B):
            for i in range(H):
                sc = keys[b, i // G] @ q[b, i] * ly["scaling"]
                sc = np.where(m[b] != 0, sc, -np.inf)
                p = np.exp(sc - sc.max())
                out[b, i] = (p / p.sum()) @ vals[b, i // G]
        o = out.reshape(B, H * D) @ w["wo"].T + w.get("bo", 0)
        if "attn_out" in w:
            o = rms(o, w["attn_out"], eps)
        h = h + o
        t = rms(h, w["mlp_in"], eps)
        y = (act(t @ w["wg"].T, cfg["act"]) * (t @ w["wu"].T)) @ w["wd"].T
        if "mlp_out" in w:
            y = rms(y, w["mlp_out"], eps)
        h = h + y
    return rms(h, final, eps) @ head.T, new


@st.composite
def problems(draw):
    Hkv = draw(st.integers(1, 3))
    H = Hkv * draw(st.integers(1, 3))
    D = draw(st.sampled_from([2, 6, 16, 32, 64]))
    d = draw(st.integers(1, 40))
    I = draw(st.integers(1, 70))
    B, n = draw(st.integers(1, 3)), draw(st.integers(0, 40))
    n_layers = draw(st.integers(1, 2))
    gemma = draw(st.booleans())
    return dict(H=H, Hkv=Hkv, D=D, d=d, I=I, vocab=draw(st.integers(1, 9)), eps=1e-6,
                act=draw(st.sampled_from(["silu", "gelu_tanh"])), B=B, n=n, spare=draw(st.integers(1, 5)),
                qk_norm=draw(st.booleans()), sandwich=gemma, bias=draw(st.booleans()),
                sliding=[draw(st.booleans()) for _ in range(n_layers)], masked=draw(st.booleans()),
                seed=draw(st.integers(0, 2**31 - 1)))


@settings(max_examples=60, deadline=None)
@given(problems())
def test_the_kernel_is_the_math(p):
    rng = np.random.default_rng(p["seed"])
    f32 = lambda *shape: (rng.standard_normal(shape) * 0.5).astype(np.float32)  # noqa: E731
    H, Hkv, D, d, I, B, n = (p[k] for k in ("H", "Hkv", "D", "d", "I", "B", "n"))
    layers = []
    for sliding in p["sliding"]:
        w = dict(attn_in=f32(d) + 1, wq=f32(H * D, d), wk=f32(Hkv * D, d), wv=f32(Hkv * D, d), wo=f32(d, H * D),
                 mlp_in=f32(d) + 1, wg=f32(I, d), wu=f32(I, d), wd=f32(d, I))
        if p["bias"]:
            w.update(bq=f32(H * D), bk=f32(Hkv * D), bv=f32(Hkv * D), bo=f32(d))
        if p["qk_norm"]:
            w.update(q_norm=f32(D) + 1, k_norm=f32(D) + 1)
        if p["sandwich"]:
            w.update(attn_out=f32(d) + 1, mlp_out=f32(d) + 1)
        layers.append(dict(w=w, sliding=sliding, scaling=float(rng.uniform(0.1, 1.0))))
    final, head = f32(d) + 1, f32(p["vocab"], d)
    pack = _C.DecodePack.from_ptrs(
        d=d, H=H, Hkv=Hkv, D=D, I=I, vocab=p["vocab"], eps=p["eps"], act=p["act"],
        layers=[{k: v.ctypes.data for k, v in ly["w"].items()} for ly in layers],
        sliding=[ly["sliding"] for ly in layers], scaling=[ly["scaling"] for ly in layers],
        final_norm=final.ctypes.data, lm_head=head.ctypes.data)
    cap = n + p["spare"]
    K = [f32(B, Hkv, cap, D) for _ in layers]
    V = [f32(B, Hkv, cap, D) for _ in layers]
    K0, V0 = [k.copy() for k in K], [v.copy() for v in V]
    x = f32(B, d)
    ang = rng.uniform(0, 6.3, (2, B, D)).astype(np.float32)
    cos, sin = np.cos(ang).astype(np.float32), np.sin(ang).astype(np.float32)
    masks = np.ones((2, B, n + 1), np.uint8)
    if p["masked"]:
        masks[:, :, :n] = rng.integers(0, 2, (2, B, n))  # the new token itself always attends
    logits = np.zeros((B, p["vocab"]), np.float32)
    pack.step_ptr(x=x.ctypes.data, logits=logits.ctypes.data, B=B, n=n, k=[k.ctypes.data for k in K],
                  v=[v.ctypes.data for v in V], cap=[cap] * len(layers), cos_full=cos[0].ctypes.data,
                  sin_full=sin[0].ctypes.data, cos_sliding=cos[1].ctypes.data, sin_sliding=sin[1].ctypes.data,
                  mask_full=masks[0].ctypes.data if p["masked"] else 0, mask_sliding=masks[1].ctypes.data,
                  num_threads=2)
    want, new = reference(p, layers, final, head, x, K0, V0, n, cos, sin, masks if p["masked"] else
                          np.stack([np.ones_like(masks[0]), masks[1]]))
    scale = max(1.0, float(np.abs(want).max()))
    np.testing.assert_allclose(logits, want, atol=2e-4 * scale, rtol=2e-4)
    for (k, v), Kl, Vl, K0l, V0l in zip(new, K, V, K0, V0):
        np.testing.assert_allclose(Kl[:, :, n], k, atol=1e-4 * max(1.0, np.abs(k).max()), rtol=1e-4)
        np.testing.assert_allclose(Vl[:, :, n], v, atol=1e-4 * max(1.0, np.abs(v).max()), rtol=1e-4)
        untouched = np.ones(cap, bool)
        untouched[n] = False
        assert np.array_equal(Kl[:, :, untouched], K0l[:, :, untouched])
        assert np.array_equal(Vl[:, :, untouched], V0l[:, :, untouched])
