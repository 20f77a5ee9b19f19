"""The ONNX graphs: the vision graph (the adapter's wrapper, bb.vision_graph()) and the decoder step with past
KV in and present KV out; both traced with torch.onnx."""

from __future__ import annotations

import contextlib
import shutil
from pathlib import Path

import numpy as np
import torch
from torch import nn
from transformers import AttentionInterface

from edgevr.errors import EdgevrError
from edgevr.export.config import ExportConfig


class _GraphCache:
    """Duck-typed transformers cache: past K/V come in as graph inputs, the concatenation goes out."""

    def __init__(self, past):
        self.past, self.present = past, [None] * len(past)

    def update(self, k, v, layer_idx, *args, **kwargs):
        pk, pv = self.past[layer_idx]
        k, v = torch.cat([pk, k], dim=2), torch.cat([pv, v], dim=2)
        self.present[layer_idx] = (k, v)
        return k, v

    def get_seq_length(self, layer_idx=0):
        return self.past[0][0].shape[2]


def _graph_attention(module, q, k, v, mask, scaling=None, **kwargs):
    """The decoder graph's attention: query heads grouped onto their K/V head by a reshape (no repeat_kv copies)
    and the additive mask Decoder builds once for all layers; ORT folds the K transpose and the scale into the
    first MatMul."""
    b, h, t, hd = q.shape
    kvh = k.shape[1]
    s = torch.matmul(q.reshape(b, kvh, -1, hd), k.transpose(2, 3)) * scaling
    s = s.reshape(b, kvh, h // kvh, t, -1) + mask[:, :, None]
    o = torch.matmul(torch.softmax(s, dim=-1).reshape(b, kvh, h // kvh * t, -1), v)
    return o.reshape(b, h, t, hd).transpose(1, 2), None


@contextlib.contextmanager
def traced_attention(bb, name: str, fn):
    """While tracing a decoder graph, its attention layers dispatch to `fn`, registered with transformers as `name`."""
    AttentionInterface.register(name, fn)
    config = bb.lm.config
    impl, config._attn_implementation = config._attn_implementation, name
    try:
        yield
    finally:
        config._attn_implementation = impl


def graph_attention(bb):
    return traced_attention(bb, "edgevr_graph", _graph_attention)


class Decoder(nn.Module):
    def __init__(self, bb):
        super().__init__()
        self.bb, self.lm, self.lm_head = bb, bb.lm, bb.model.lm_head
        self.n_layers = bb.text_config.num_hidden_layers

    def forward(self, inputs_embeds, position_ids, attention_mask, sliding_mask, *past):
        cache = _GraphCache([(past[2 * i], past[2 * i + 1]) for i in range(self.n_layers)])
        neg = torch.finfo(inputs_embeds.dtype).min
        masks = {"full_attention": torch.where(attention_mask, 0.0, neg),
                 "sliding_attention": torch.where(sliding_mask, 0.0, neg)}
        hidden, _ = self.bb.llm(inputs_embeds, position_ids, masks, cache=cache, use_cache=True)
        logits = self.bb.logits(hidden[:, -1:])[:, 0]  # 3-D through lm_head: MatMul, not Gemm
        return (logits, hidden, *[t for kv in cache.present for t in kv])


def kv_names(n_layers: int, prefix: str) -> list[str]:
    return [f"{prefix}_{kv}_{i}" for i in range(n_layers) for kv in ("key", "value")]


def head_dim(bb) -> int:
    return int(bb.lm.layers[0].self_attn.head_dim)


def _export(module, args, path: Path, input_names, output_names, dynamic: dict, cfg: ExportConfig):
    """dynamic: {input name: {axis: name}} and {output name: {axis: name}}. Graphs over 1.5 GiB of weights get
    one external-data file, PATH.data."""
    module, large = module.eval(), _is_large(module)
    with torch.no_grad():
        if cfg.exporter == "torchscript":
            import warnings

            # the legacy exporter writes one file per tensor next to a large graph: keep those in a scratch dir
            target = path.parent / f".{path.stem}.scratch" / path.name if large else path
            target.parent.mkdir(exist_ok=True)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                torch.onnx.export(module, args, str(target), dynamo=False, input_names=input_names,
                                  output_names=output_names, dynamic_axes=dynamic, opset_version=cfg.opset,
                                  do_constant_folding=True)
            if large:
                import onnx

                onnx.save_model(onnx.load(str(target)), str(path), save_as_external_data=True,
                                all_tensors_to_one_file=True, location=path.name + ".data")
                shutil.rmtree(target.parent)
        else:
            A = torch.export.Dim.AUTO
            shapes = [{ax: A for ax in dynamic.get(n, {})} or None for n in input_names]
            n_fixed = len(args) - len([n for n in input_names if n.startswith("past_")])
            ds = tuple(shapes[:n_fixed]) + ((tuple(shapes[n_fixed:]),) if n_fixed < len(args) else ())
            prog = torch.onnx.export(module, args, None, dynamo=True, input_names=input_names,
                                     output_names=output_names, dynamic_shapes=ds, opset_version=max(cfg.opset, 18),
                                     verbose=False)
            prog.save(str(path), external_data=large)


def _is_large(module) -> bool:
    return sum(p.numel() * p.element_size() for p in module.parameters()) > 1.5 * 2 ** 30


def export_vision(bb, proc, image, path: Path, cfg: ExportConfig) -> None:
    module, names, dynamic = bb.vision_graph()
    px = proc(image)
    feeds = {**px.feeds, "hint": np.zeros((px.n_patches, bb.vision_width), dtype=np.float32)}
    if set(feeds) != set(names):
        raise EdgevrError(f"the preprocessor's feeds {sorted(feeds)} are not the vision graph's inputs {sorted(names)}")
    args = tuple(torch.from_numpy(np.ascontiguousarray(feeds[n])) for n in names)
    _export(module, args, path, names, ["image_embeds"], dynamic, cfg)


def export_decoder(bb, path: Path, cfg: ExportConfig) -> None:
    tc = bb.text_config
    n, nkv, hd, d = tc.num_hidden_layers, tc.num_key_value_heads, head_dim(bb), bb.llm_width
    T, S = 3, 4  # T >= 2 so the query length is not specialised to 1
    x = torch.randn(1, T, d)
    pos = torch.arange(S, S + T)[None]
    if bb.mrope:
        pos = pos[None].expand(3, -1, -1).contiguous()
    mask = torch.ones(1, 1, T, S + T, dtype=torch.bool).tril(S)
    past = [torch.randn(1, nkv, S, hd) for _ in range(2 * n)]
    names = ["inputs_embeds", "position_ids", "attention_mask", "sliding_mask"] + kv_names(n, "past")
    outs = ["logits", "hidden_states"] + kv_names(n, "present")
    dynamic = {"inputs_embeds": {1: "q"}, "position_ids": {pos.dim() - 1: "q"},
               "attention_mask": {2: "q", 3: "kv"}, "sliding_mask": {2: "q", 3: "kv"},
               "hidden_states": {1: "q"}}
    dynamic.update({k: {2: "past"} for k in kv_names(n, "past")})
    dynamic.update({k: {2: "kv"} for k in kv_names(n, "present")})
    with graph_attention(bb):
        _export(Decoder(bb), (x, pos, mask, mask.clone(), *past), path, names, outs, dynamic, cfg)
