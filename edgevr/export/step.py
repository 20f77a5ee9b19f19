"""decoder_step.onnx: the decode step specialised to one new token. Each layer's attention is onnxruntime's
com.microsoft.GroupQueryAttention over KV buffers of a dynamic capacity (1, nkv, C, hd): the runtime binds each
past_* input and its present_* output to the same buffer, so the op writes the new column in place (at seqlens_k)
instead of concatenating the cache. RoPE (M-RoPE too) is applied by transformers before the attention call
(do_rotary=0); Gemma's sliding layers use local_window_size (the last `window` keys, as index.decode_masks)."""

from __future__ import annotations

import contextlib
import hashlib
import shutil
from pathlib import Path

import torch
from torch import nn

from edgevr.export.graphs import _is_large, head_dim, kv_names, traced_attention

STEP_FILE = "decoder_step.onnx"


class _Gqa(torch.autograd.Function):
    """Eager: the op's semantics (the new K/V written at column seqlens_k, attention over the first total keys);
    exported: one GroupQueryAttention node."""

    @staticmethod
    def forward(ctx, q, k, v, pk, pv, seqlens_k, total, heads, kv_heads, scale, window):
        n, hd = int(seqlens_k[0]), pk.shape[-1]
        pk, pv = pk.clone(), pv.clone()
        pk[:, :, n] = k.reshape(kv_heads, hd)
        pv[:, :, n] = v.reshape(kv_heads, hd)
        lo = 0 if window < 0 else max(0, n + 1 - window)
        qh = q.reshape(kv_heads, heads // kv_heads, hd)
        s = torch.einsum("kgd,ktd->kgt", qh, pk[0, :, lo:n + 1]) * scale
        o = torch.einsum("kgt,ktd->kgd", torch.softmax(s, -1), pv[0, :, lo:n + 1])
        return o.reshape(1, 1, heads * hd), pk, pv

    @staticmethod
    def symbolic(g, q, k, v, pk, pv, seqlens_k, total, heads, kv_heads, scale, window):
        out, pk2, pv2 = g.op("com.microsoft::GroupQueryAttention", q, k, v, pk, pv, seqlens_k, total, outputs=3,
                             num_heads_i=heads, kv_num_heads_i=kv_heads, scale_f=scale, local_window_size_i=window,
                             do_rotary_i=0)
        pk2.setType(pk.type())
        pv2.setType(pv.type())
        return out, pk2, pv2


class _StepCache:
    """Duck-typed transformers cache: update() hands the new K/V (after RoPE) to the attention, which owns the
    buffers."""

    def __init__(self, past):
        self.past = past

    def update(self, k, v, layer_idx, *args, **kwargs):
        return k, v

    def get_seq_length(self, layer_idx=0):
        return self.past[0][0].shape[2]


_STATE: dict = {}


def _step_attention(module, q, k, v, mask, scaling=None, dropout=0.0, sliding_window=None, softcap=None,
                    **kwargs):
    if softcap:
        raise NotImplementedError("GroupQueryAttention step graph: attention softcapping")
    h, kvh, hd = int(q.shape[1]), int(k.shape[1]), int(q.shape[3])  # ints: the tracer hands shapes as tensors
    pk, pv = _STATE["past"][module.layer_idx]
    flat = lambda x: x.transpose(1, 2).reshape(1, 1, -1)  # noqa: E731  BNSH (1, n, 1, hd) -> BSH
    o, pk, pv = _Gqa.apply(flat(q), flat(k), flat(v), pk, pv, _STATE["seqlens_k"], _STATE["total"], h, kvh,
                           float(scaling if scaling is not None else hd ** -0.5), int(sliding_window or -1))
    _STATE["present"][module.layer_idx] = (pk, pv)
    return o.reshape(1, 1, h, hd), None


@contextlib.contextmanager
def step_attention(bb):
    try:
        with traced_attention(bb, "edgevr_step", _step_attention):
            yield
    finally:
        _STATE.clear()


class StepDecoder(nn.Module):
    """(inputs_embeds (1,1,d), position_ids (3,1,1) or (1,1), seqlens_k (1,) int32 = keys before this token,
    total_sequence_length () int32 = seqlens_k + 1, past KV buffers (1,nkv,C,hd)) -> logits, present KV (the same
    buffers, the new column written)."""

    def __init__(self, bb):
        super().__init__()
        self.bb, self.lm, self.lm_head = bb, bb.lm, bb.model.lm_head
        self.n_layers = bb.text_config.num_hidden_layers

    def forward(self, inputs_embeds, position_ids, seqlens_k, total_sequence_length, *past):
        pairs = [(past[2 * i], past[2 * i + 1]) for i in range(self.n_layers)]
        _STATE.update(past=pairs, seqlens_k=seqlens_k, total=total_sequence_length,
                      present=[None] * self.n_layers)
        unused = torch.zeros(1, 1, 1, 1)  # the op masks from seqlens_k; the layers pass the mask through
        hidden, _ = self.bb.llm(inputs_embeds, position_ids, {"full_attention": unused, "sliding_attention": unused},
                                cache=_StepCache(pairs), use_cache=True)
        logits = self.bb.logits(hidden)[:, 0]
        return (logits, *[t for kv in _STATE["present"] for t in kv])


def step_inexact(bb) -> str | None:
    """Why the step graph cannot reproduce decoder.onnx for this backbone (None: it can)."""
    if getattr(bb.text_config, "attn_logit_softcapping", None):
        return "attention softcapping (GroupQueryAttention's softcap is applied differently)"
    return None


def export_step(bb, path: Path, decoder: Path) -> None:
    """Trace StepDecoder (legacy exporter: the custom op is an autograd.Function's symbolic), then give every
    initializer that equals one of decoder.onnx's that one's name: the same exported weights, by name, through
    quantisation too (share_weights then stores them once)."""
    import warnings

    tc = bb.text_config
    n, nkv, hd, d = tc.num_hidden_layers, tc.num_key_value_heads, head_dim(bb), bb.llm_width
    C, past_len = 8, 5
    x = torch.randn(1, 1, d)
    pos = torch.tensor([[past_len]])
    if bb.mrope:
        pos = pos[None].expand(3, -1, -1).contiguous()
    past = [torch.randn(1, nkv, C, hd) for _ in range(2 * n)]
    args = (x, pos, torch.tensor([past_len], dtype=torch.int32), torch.tensor(past_len + 1, dtype=torch.int32),
            *past)
    names = ["inputs_embeds", "position_ids", "seqlens_k", "total_sequence_length"] + kv_names(n, "past")
    outs = ["logits"] + kv_names(n, "present")
    dynamic = {k: {2: "capacity"} for k in kv_names(n, "past") + kv_names(n, "present")}
    module = StepDecoder(bb).eval()
    large = _is_large(module)  # as decoder.onnx: over 1.5 GiB of weights go to one PATH.data file
    target = path.parent / f".{path.stem}.scratch" / path.name if large else path
    target.parent.mkdir(exist_ok=True)
    with step_attention(bb), torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(module, args, str(target), dynamo=False, input_names=names, output_names=outs,
                          dynamic_axes=dynamic, opset_version=17, do_constant_folding=True,
                          custom_opsets={"com.microsoft": 1})
    share_names(target, decoder, path, large)
    if large:
        shutil.rmtree(target.parent)


def _digest(t) -> tuple:
    from onnx import numpy_helper

    a = numpy_helper.to_array(t)
    return a.dtype.str, a.shape, hashlib.sha256(a.tobytes()).hexdigest()


def share_names(path: Path, decoder: Path, out: Path, large: bool) -> None:
    import onnx

    ref = {_digest(t): t.name for t in onnx.load(str(decoder)).graph.initializer if len(t.dims)}
    m = onnx.load(str(path))
    taken = {t.name for t in m.graph.initializer}
    rename = {}
    for t in m.graph.initializer:
        name = ref.get(_digest(t)) if len(t.dims) else None
        if name and name != t.name and name not in taken:
            rename[t.name], taken = name, taken | {name}
            t.name = name
    for node in m.graph.node:
        node.input[:] = [rename.get(i, i) for i in node.input]
    onnx.save_model(m, str(out), save_as_external_data=large, all_tensors_to_one_file=True,
                    location=out.name + ".data")


SHARED_DATA = "decoder.onnx.data"  # decoder.onnx's external data (a large graph's PATH.data), read by both graphs
MIN_SHARED = 64  # bytes: smaller initializers (scalars, shapes) stay inside each graph
ALIGN = 4096  # onnxruntime maps a tensor at a page-aligned offset into memory instead of reading it


def _key(t) -> tuple:
    return t.data_type, tuple(t.dims), hashlib.sha256(t.raw_data).digest()


def _point(t, offset: int, length: int) -> None:
    from onnx.external_data_helper import set_external_data

    set_external_data(t, SHARED_DATA, offset, length)
    t.ClearField("raw_data")


def _write_shared(root: Path) -> dict:
    """decoder.onnx's initializers of MIN_SHARED bytes or more into decoder.onnx.data (equal tensors once, those
    of a page or more page-aligned); returns {_key: (offset, length)}."""
    import onnx

    path, at = root / "decoder.onnx", {}
    model = onnx.load(str(path))
    tmp = root / f".{SHARED_DATA}.tmp"
    with open(tmp, "wb") as f:
        for t in model.graph.initializer:
            if len(t.raw_data) < MIN_SHARED:
                continue
            k = _key(t)
            if k not in at:
                f.seek(-f.tell() % (ALIGN if len(t.raw_data) >= ALIGN else 64), 1)
                at[k] = f.tell(), f.write(t.raw_data)
            _point(t, *at[k])
    tmp.replace(root / SHARED_DATA)
    onnx.save_model(model, str(path))
    return at


def share_weights(root: Path) -> dict:
    """One copy on disk of what decoder.onnx and decoder_step.onnx both hold, after quantisation (so the quantised
    weights, scales and zero points): each step-graph initializer with the type, shape and bytes of one in
    decoder.onnx.data points at it there; the others stay in decoder_step.onnx. Returns the manifest's account."""
    import onnx

    at = _write_shared(root)
    path = root / STEP_FILE
    model = onnx.load(str(path))
    shared = own = 0
    for t in model.graph.initializer:
        hit = at.get(_key(t)) if len(t.raw_data) >= MIN_SHARED else None
        if hit:
            _point(t, *hit)
            shared += hit[1]
        else:
            own += len(t.raw_data)
    onnx.save_model(model, str(path))
    path.with_name(path.name + ".data").unlink(missing_ok=True)  # a large step graph's own copy
    return dict(weights=SHARED_DATA, shared_bytes=shared, own_bytes=own)


def export_step_graph(bb, root: Path, cfg) -> dict:
    """decoder_step.onnx where it reproduces decoder.onnx (checked on a random cache); the manifest's
    decode_step section either way (file null and the reason where the runtime keeps the old path)."""
    why = step_inexact(bb) if cfg.decode_step else "not asked for (ExportConfig.decode_step=False)"
    if why is None:
        try:
            export_step(bb, root / STEP_FILE, root / "decoder.onnx")
            err = step_error(bb, root)
        except Exception as e:  # an optional graph: the artifact keeps the old path
            err, why = None, f"the step graph's export failed: {type(e).__name__}: {str(e)[:200]}"
        if err is not None and err > STEP_TOL:
            why = f"the step graph differs from decoder.onnx by {err:.2e} (> {STEP_TOL})"
    if why is not None:
        for f in root.glob(STEP_FILE + "*"):
            f.unlink()
        shutil.rmtree(root / f".{Path(STEP_FILE).stem}.scratch", ignore_errors=True)
        return dict(file=None, reason=why)
    return dict(file=STEP_FILE, attention="com.microsoft.GroupQueryAttention", kv="in_place", max_error=err)


STEP_TOL = 1e-4  # max |d| / max(1, max |ref|) over the logits and the KV columns


def step_error(bb, root: Path) -> float:
    """One step on a random cache, decoder_step.onnx vs decoder.onnx (fp32): max |d| / max(1, max |ref|) over the
    logits and the present KV."""
    import numpy as np
    import onnxruntime as ort

    from edgevr import index

    tc = bb.text_config
    n, nkv, hd, d = tc.num_hidden_layers, tc.num_key_value_heads, head_dim(bb), bb.llm_width
    window = bb.attention_spec().sliding_window
    past = (window or 4) + 5
    rng = np.random.default_rng(0)
    kv = {k: rng.standard_normal((1, nkv, past, hd)).astype(np.float32) for k in kv_names(n, "past")}
    x = rng.standard_normal((1, 1, d)).astype(np.float32)
    pos = np.full((3, 1, 1) if bb.mrope else (1, 1), past, dtype=np.int64)
    full, sliding = index.decode_masks(np.ones((1, past + 1), dtype=np.int64), window)
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    sess = lambda f: ort.InferenceSession(str(root / f), opts, providers=["CPUExecutionProvider"])  # noqa: E731
    dec = sess("decoder.onnx")
    feeds = {"inputs_embeds": x, "position_ids": pos, "attention_mask": full, **kv}
    if "sliding_mask" in {i.name for i in dec.get_inputs()}:
        feeds["sliding_mask"] = sliding
    ref = dict(zip([o.name for o in dec.get_outputs()], dec.run(None, feeds)))
    del dec  # one session's weights in memory at a time
    bufs = {k: np.concatenate([v, np.zeros((1, nkv, 3, hd), np.float32)], 2) for k, v in kv.items()}
    step = sess(STEP_FILE)
    got = dict(zip([o.name for o in step.get_outputs()], step.run(None, {
        "inputs_embeds": x, "position_ids": pos, "seqlens_k": np.array([past], np.int32),
        "total_sequence_length": np.array(past + 1, np.int32), **bufs})))
    rel = lambda a, r: float(np.abs(a - r).max() / max(1.0, np.abs(r).max()))  # noqa: E731
    return max([rel(got["logits"], ref["logits"])] + [rel(got[k][:, :, :past + 1], ref[k])
                                                      for k in kv_names(n, "present")])
