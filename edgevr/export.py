"""`edgevr export`: an artifact directory the torch-free runtime (edgevr.deploy) runs with onnxruntime.

vision.onnx   pixels (+ host-computed index tensors for Qwen's dynamic resolution) + an additive `hint` at the
              patch embeddings -> image embeddings at LLM width. Qwen/OneVision attention is rewritten as sdpa
              (Qwen's window blocks batched over host-computed padded windows), so one graph takes any grid.
decoder.onnx  inputs_embeds, position ids ((3, 1, T) for M-RoPE), bool attention mask(s), past KV -> last-token
              logits, final hidden states, present KV (the fast loop's pass-1 cache reuse, on ORT).
embed_tokens.npy, reasoner.npz (the fused kernel's weights), tokenizer.json, chat_template.jinja,
preprocessor_config.json and manifest.json (dims, sequence strings, quantisation, sha256 of every file and the
validation report of the artifact against the torch loop).
"""

from __future__ import annotations

import contextlib
import json
import math
import shutil
import sys
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from transformers import AttentionInterface

from edgevr.deploy.artifact import FORMAT, MANIFEST_VERSION, hash_files
from edgevr.errors import EdgevrError

QUANTS = ("none", "int8", "int4")
EXPORTERS = ("torchscript", "dynamo")
# Defaults of the validation gate per quantisation: max |dlogits|, max relative L2 of the logits, min greedy-token
# agreement, max relative error of the image embeddings. fp32 is exact up to float reordering.
GATES = {
    "none": dict(max_dlogits=1e-3, max_rel_dlogits=1e-4, min_agreement=1.0, max_image_rel=1e-4),
    "int8": dict(max_dlogits=math.inf, max_rel_dlogits=0.05, min_agreement=0.5, max_image_rel=1e-4),
    "int4": dict(max_dlogits=math.inf, max_rel_dlogits=0.4, min_agreement=0.0, max_image_rel=1e-4),
}
VISION_INT8_IMAGE_REL = 0.05
FIXTURES = [((120, 90), "What is in front of the robot?"), ((90, 140), "Is it safe to walk to the left?")]


class GateFailed(EdgevrError):
    """The artifact does not reproduce the torch loop within the thresholds."""


@dataclass
class ExportConfig:
    model: str = "tiny-qwen2.5-vl"
    reasoner: str | None = "random:0"
    out: str = "artifact"
    quant: str = "none"  # none | int8 | int4 (LLM weights)
    int4_block: int = 32
    int4_sym: bool = True
    hqq: bool = False
    int8_method: str = "nbits"  # nbits (8-bit MatMulNBits, weight-only) | dynamic (quantize_dynamic QInt8)
    vision_quant: str = "none"  # none | int8
    accuracy_level: int | None = None  # MatMulNBits compute precision (None: ORT default, fp32 on CPU)
    opset: int = 17
    exporter: str = "torchscript"
    order: str = "image_first"
    ablation: str | None = None
    seed: int = 0
    max_dlogits: float | None = None  # None: the GATES default for the quantisation
    max_rel_dlogits: float | None = None
    min_agreement: float | None = None
    max_image_rel: float | None = None
    fixture_tokens: int = 8
    force: bool = False

    def gate(self) -> dict:
        g = dict(GATES[self.quant])
        if self.vision_quant == "int8":
            g["max_image_rel"] = VISION_INT8_IMAGE_REL
        for k in g:
            if getattr(self, k) is not None:
                g[k] = getattr(self, k)
        return g


# --- graphs (the vision graph's wrapper is the adapter's: bb.vision_graph()) --------------------------------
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
def graph_attention(bb):
    """While tracing the decoder, its attention layers dispatch to _graph_attention (registered on first use)."""
    AttentionInterface.register("edgevr_graph", _graph_attention)
    config = bb.lm.config
    impl, config._attn_implementation = config._attn_implementation, "edgevr_graph"
    try:
        yield
    finally:
        config._attn_implementation = impl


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


# --- exporting ---------------------------------------------------------------------------------------------------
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


# --- quantisation --------------------------------------------------------------------------------------------------
def quantize_graph(path: Path, bits: int, cfg: ExportConfig) -> None:
    """Weight quantisation of every MatMul with a constant weight, in place."""
    import logging

    import onnx

    for name in ("onnxruntime.quantization", "onnxruntime.quantization.matmul_nbits_quantizer"):
        logging.getLogger(name).setLevel(logging.WARNING)

    large = path.with_name(path.name + ".data").exists()
    if bits == 8 and cfg.int8_method == "dynamic":
        from onnxruntime.quantization import QuantType, quantize_dynamic

        tmp = path.with_name(path.stem + ".q.onnx")
        quantize_dynamic(str(path), str(tmp), weight_type=QuantType.QInt8, op_types_to_quantize=["MatMul"],
                         per_channel=True, use_external_data_format=large)
        tmp.replace(path)
        return
    from onnxruntime.quantization.matmul_nbits_quantizer import (DefaultWeightOnlyQuantConfig,
                                                                 HQQWeightOnlyQuantConfig, MatMulNBitsQuantizer)

    block = cfg.int4_block
    if cfg.hqq and bits == 4:
        algo = HQQWeightOnlyQuantConfig(block_size=block, bits=bits)
    else:
        algo = DefaultWeightOnlyQuantConfig(block_size=block, is_symmetric=cfg.int4_sym, bits=bits,
                                            accuracy_level=cfg.accuracy_level)
    q = MatMulNBitsQuantizer(onnx.load(str(path)), bits=bits, block_size=block, is_symmetric=cfg.int4_sym,
                             accuracy_level=cfg.accuracy_level, algo_config=algo, op_types_to_quantize=("MatMul",))
    import warnings

    with warnings.catch_warnings():  # HQQ converts read-only numpy weights to torch
        warnings.simplefilter("ignore", UserWarning)
        q.process()
    q.model.save_model_to_file(str(path), use_external_data_format=large)


def weight_bytes(path: Path) -> dict:
    """Bytes of the graph's weights: all initializers, the quantised MatMul weights (packed + scales + zero points)
    and what those weights take in fp16; MatMul/Gemm nodes whose constant weight stayed unquantised."""
    import onnx
    from onnx.helper import tensor_dtype_to_np_dtype

    model = onnx.load(str(path), load_external_data=False)  # sizes from the headers: no weights in memory
    inits = {t.name: t for t in model.graph.initializer}
    size = {k: int(np.prod(t.dims)) * tensor_dtype_to_np_dtype(t.data_type).itemsize for k, t in inits.items()}
    out = dict(total=sum(size.values()), quantized=0, quantized_fp16=0, quantized_ops=0, unquantized_matmuls=0,
               unquantized_matmul_bytes=0)
    for node in model.graph.node:
        if node.op_type == "MatMulNBits":
            attrs = {a.name: a.i for a in node.attribute}
            out["quantized"] += sum(size.get(i, 0) for i in node.input[1:4])
            out["quantized_fp16"] += attrs["K"] * attrs["N"] * 2
            out["quantized_ops"] += 1
        elif node.op_type in ("DynamicQuantizeMatMul", "MatMulInteger"):
            w = node.input[1]
            if w in inits:
                out["quantized"] += sum(size.get(i, 0) for i in node.input[1:] if i in inits)
                out["quantized_fp16"] += int(np.prod(inits[w].dims)) * 2
                out["quantized_ops"] += 1
        elif node.op_type in ("MatMul", "Gemm") and len(node.input) > 1 and node.input[1] in inits:
            out["unquantized_matmuls"] += 1
            out["unquantized_matmul_bytes"] += size[node.input[1]]
    return out


# --- tables, manifest --------------------------------------------------------------------------------------------
def sequence_section(bb) -> dict:
    from edgevr.sequence import ANSWER_CUE

    tok = bb.tokenizer.convert_ids_to_tokens(bb.image_token_id)
    span0, span1 = bb.image_span(0), bb.image_span(1)
    cut = next(i for i in range(len(span0) + 1) if span0[:i] + tok + span0[i:] == span1)
    tmpl_vars = {k: v for k, v in bb.tokenizer.special_tokens_map.items()}
    return dict(placeholder=bb.placeholder, image_token=tok, span_prefix=span0[:cut], span_suffix=span0[cut:],
                cue=ANSWER_CUE, template_vars=tmpl_vars,
                max_positions=getattr(bb.text_config, "max_position_embeddings", None))


def backbone_section(bb) -> dict:
    tc = bb.text_config
    return dict(kind=bb.kind, name=bb.name, llm_width=bb.llm_width, vision_width=bb.vision_width, slots=bb.slots,
                n_layers=tc.num_hidden_layers, n_kv_heads=tc.num_key_value_heads, head_dim=head_dim(bb),
                vocab=int(bb.model.get_input_embeddings().num_embeddings), image_token_id=bb.image_token_id,
                eos_ids=sorted(int(e) for e in bb.eos_ids), params=int(sum(p.numel() for p in bb.model.parameters())),
                **bb.attention_section())


def write_tables(bb, reasoner, root: Path, quant: str) -> None:
    with torch.no_grad():
        emb = bb.model.get_input_embeddings()
        table = emb(torch.arange(emb.num_embeddings)).float().numpy()  # Gemma's sqrt(d) scale included
    np.save(root / "embed_tokens.npy", table.astype(np.float16 if quant != "none" else np.float32))
    if reasoner is not None:
        np.savez(root / "reasoner.npz", **{k: v.float().numpy() for k, v in reasoner.weights().items()})
    (root / "tokenizer.json").write_text(bb.tokenizer.backend_tokenizer.to_str())
    (root / "chat_template.jinja").write_text(bb.tokenizer.chat_template)
    ip = {k: (int(v) if k == "resample" else v) for k, v in bb.image_processor.to_dict().items()}
    (root / "preprocessor_config.json").write_text(json.dumps(ip, indent=2, default=list) + "\n")


def manifest(bb, reasoner, cfg: ExportConfig, sizes: dict) -> dict:
    files = dict(vision="vision.onnx", decoder="decoder.onnx", embed="embed_tokens.npy", tokenizer="tokenizer.json",
                 chat_template="chat_template.jinja", preprocessor="preprocessor_config.json")
    if reasoner is not None:
        files["reasoner"] = "reasoner.npz"
    import edgevr

    return dict(format=FORMAT, version=MANIFEST_VERSION, edgevr_version=edgevr.__version__,
                backbone=backbone_section(bb), order=cfg.order, ablation=cfg.ablation,
                reasoner=dict(asdict(reasoner.cfg)) if reasoner is not None else None,
                sequence=sequence_section(bb), preprocess=bb.preprocess_section(), files=files,
                opset=cfg.opset if cfg.exporter == "torchscript" else max(cfg.opset, 18), exporter=cfg.exporter,
                quantization=dict(llm=cfg.quant, vision=cfg.vision_quant, int4_block=cfg.int4_block,
                                  symmetric=cfg.int4_sym, hqq=cfg.hqq, int8_method=cfg.int8_method,
                                  accuracy_level=cfg.accuracy_level, bytes=sizes))


# --- validation ----------------------------------------------------------------------------------------------------
def fixture_image(size, seed: int):
    from PIL import Image

    rng = np.random.RandomState(seed)
    return Image.fromarray(rng.randint(0, 255, (size[1], size[0], 3), dtype=np.uint8))


def _rel(a, b) -> float:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30))


def _worst(*xs: float) -> float:
    """max that keeps NaN (Python's max drops it depending on argument order)."""
    return float(np.max(np.asarray(xs, dtype=np.float64)))


def validate(bb, reasoner, root: Path, cfg: ExportConfig, fixtures=FIXTURES) -> dict:
    """The artifact vs the torch loop (Engine, mode loop, keep_logits) on fixture images: the artifact decodes
    teacher-forced on torch's greedy tokens, so every step compares logits after the same prefix: max |dlogits|,
    max relative L2, top-1 agreement per step; exact_tokens compares the free-running greedy tokens; image
    embeddings (original, and re-encoded with torch's own z) by relative L2."""
    from edgevr.deploy import DeployEngine
    from edgevr.driver import layout
    from edgevr.runtime import Engine

    eng = Engine(bb, reasoner, order=cfg.order, ablation=cfg.ablation, keep_logits=True)
    dep = DeployEngine(root, device="cpu", keep_logits=True, check_hashes=False)
    rep = dict(fixtures=len(fixtures), tokens=cfg.fixture_tokens, max_dlogits=0.0, max_rel_dlogits=0.0,
               token_agreement=0.0, exact_tokens=True, image_embeds_rel=0.0, reencoded_rel=0.0, cases=[])
    for i, (size, prompt) in enumerate(fixtures):
        img = fixture_image(size, seed=i)
        ref = eng.answer(img, prompt, mode="loop", max_new_tokens=cfg.fixture_tokens)
        free = dep.answer(img, prompt, mode="loop", max_new_tokens=cfg.fixture_tokens)
        got = dep.answer(img, prompt, mode="loop", force_tokens=ref.tokens)  # teacher-forced on torch's tokens
        dl = [float(np.abs(g - r.numpy()).max()) for g, r in zip(got.logits, ref.logits)]
        rl = [_rel(g, r.numpy()) for g, r in zip(got.logits, ref.logits)]
        agree = float(np.mean([a == b for a, b in zip(got.tokens, ref.tokens)]))
        # image embeddings: the original, and re-encoded with the torch loop's own z (the same steps the driver runs)
        tb, ob = eng.backend, dep.backend
        im, px = tb.preprocess(img), ob.preprocess(img)
        with torch.no_grad():
            h_ref = tb.encode([im])
            e_rel = _rel(ob.encode([px])[0], h_ref[0].numpy())
            r_rel = 0.0
            if reasoner is not None:
                seq = layout(tb, [im], [eng.driver.plan(im, prompt, baseline=True)], pass2=False)
                hidden, _, _ = tb.prefill(seq, 0, seq.L1, tb.cat(h_ref), None)
                z = eng.driver._z(hidden, seq, 0, 0)
                r_rel = _rel(ob.reencode(px, z.numpy()), tb.reencode(im, z).numpy())
        rep["cases"].append(dict(size=list(size), torch_tokens=ref.tokens, onnx_tokens=free.tokens,
                                 max_dlogits=_worst(*dl), max_rel_dlogits=_worst(*rl), agreement=agree,
                                 image_embeds_rel=e_rel, reencoded_rel=r_rel))
        rep["max_dlogits"] = _worst(rep["max_dlogits"], *dl)
        rep["max_rel_dlogits"] = _worst(rep["max_rel_dlogits"], *rl)
        rep["token_agreement"] += agree / len(fixtures)
        rep["exact_tokens"] &= ref.tokens == free.tokens
        rep["image_embeds_rel"] = _worst(rep["image_embeds_rel"], e_rel)
        rep["reencoded_rel"] = _worst(rep["reencoded_rel"], r_rel)
    return rep


def check_gate(rep: dict, gate: dict, quant: str) -> list[str]:
    bad = []
    measured = ("max_dlogits", "max_rel_dlogits", "token_agreement", "image_embeds_rel", "reencoded_rel")
    nonfinite = [k for k in measured if not math.isfinite(rep[k])]
    nonfinite += [f"case {i} {k}" for i, c in enumerate(rep["cases"]) for k in c
                  if isinstance(c[k], float) and not math.isfinite(c[k])]
    if nonfinite:
        bad.append(f"non-finite {', '.join(nonfinite)} (NaN/inf weights or activations)")
    if quant == "none" and not rep["exact_tokens"]:
        bad.append("greedy tokens differ from the torch loop")
    if rep["max_dlogits"] > gate["max_dlogits"]:
        bad.append(f"max |dlogits| {rep['max_dlogits']:.3g} > {gate['max_dlogits']:.3g}")
    if rep["max_rel_dlogits"] > gate["max_rel_dlogits"]:
        bad.append(f"relative dlogits {rep['max_rel_dlogits']:.3g} > {gate['max_rel_dlogits']:.3g}")
    if rep["token_agreement"] < gate["min_agreement"]:
        bad.append(f"token agreement {rep['token_agreement']:.3f} < {gate['min_agreement']:.3f}")
    worst = max(rep["image_embeds_rel"], rep["reencoded_rel"])
    if worst > gate["max_image_rel"]:
        bad.append(f"image-embedding relative error {worst:.3g} > {gate['max_image_rel']:.3g}")
    return bad


# --- the command -------------------------------------------------------------------------------------------------
def export_artifact(cfg: ExportConfig, bb=None, reasoner=None, progress: bool = True) -> dict:
    """Write cfg.out; returns the manifest. Raises GateFailed (after removing the partial directory for fp32,
    or keeping the artifact with its failing report for int8/int4)."""
    from tqdm import tqdm

    from edgevr.deploy.preprocess import build_processor

    if cfg.quant not in QUANTS:
        raise EdgevrError(f"unknown --quant {cfg.quant!r} for export; use one of {', '.join(QUANTS)}")
    if cfg.vision_quant not in ("none", "int8"):
        raise EdgevrError(f"unknown --vision-quant {cfg.vision_quant!r}; use none or int8")
    if cfg.exporter not in EXPORTERS:
        raise EdgevrError(f"unknown --exporter {cfg.exporter!r}; use one of {', '.join(EXPORTERS)}")
    if cfg.int4_block < 16 or cfg.int4_block & (cfg.int4_block - 1):
        raise EdgevrError(f"--int4-block {cfg.int4_block}: must be a power of two >= 16")
    out = Path(cfg.out)
    if out.exists() and not cfg.force:
        raise EdgevrError(f"{out} already exists; pass --force to replace it")
    steps = ["load", "vision graph", "decoder graph", "tables", "quantise", "validate", "manifest"]
    bar = tqdm(total=len(steps), desc="export", disable=not progress, file=sys.stderr)

    def stage(name):
        bar.set_postfix_str(name)

    stage("load")
    if bb is None:
        from edgevr.backbones import load_backbone
        from edgevr.reasoner import resolve_reasoner

        bb = load_backbone(cfg.model, dtype="fp32", seed=cfg.seed)
        spec = None if cfg.ablation == "duplicate_image" else cfg.reasoner
        reasoner = resolve_reasoner(spec, bb, no_mlp=cfg.ablation == "no_mlp")
    if reasoner is None and cfg.ablation != "duplicate_image":
        raise EdgevrError("export needs a reasoner: pass --reasoner DIR or random:SEED")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    keep = False
    try:
        bar.update(1)
        stage("vision graph")
        proc = build_processor(bb.preprocess_section())
        export_vision(bb, proc, fixture_image(FIXTURES[0][0], 0), tmp / "vision.onnx", cfg)
        bar.update(1)
        stage("decoder graph")
        export_decoder(bb, tmp / "decoder.onnx", cfg)
        bar.update(1)
        stage("tables")
        write_tables(bb, reasoner, tmp, cfg.quant)
        bar.update(1)
        stage("quantise")
        fp32 = weight_bytes(tmp / "decoder.onnx")
        if cfg.quant != "none":
            quantize_graph(tmp / "decoder.onnx", 8 if cfg.quant == "int8" else 4, cfg)
        if cfg.vision_quant == "int8":
            quantize_graph(tmp / "vision.onnx", 8, cfg)
        sizes = byte_report(tmp, fp32)
        bar.update(1)
        stage("validate")
        m = manifest(bb, reasoner, cfg, sizes)
        (tmp / "manifest.json").write_text(json.dumps(m, indent=2) + "\n")
        rep = validate(bb, reasoner, tmp, cfg)
        gate = cfg.gate()
        bad = check_gate(rep, gate, cfg.quant)
        rep.update(passed=not bad, failures=bad, thresholds={k: (None if v == math.inf else v)
                                                              for k, v in gate.items()})
        bar.update(1)
        stage("manifest")
        if bad and cfg.quant == "none":
            raise GateFailed(f"export of {cfg.model} failed validation against the torch loop: {'; '.join(bad)}")
        m["validation"] = rep
        m["sha256"] = hash_files(tmp)
        (tmp / "manifest.json").write_text(json.dumps(m, indent=2) + "\n")
        if out.exists():
            shutil.rmtree(out)
        tmp.rename(out)
        keep = True
        bar.update(1)
        if bad:
            raise GateFailed(f"{cfg.quant} artifact written to {out}, but outside the validation thresholds: "
                             f"{'; '.join(bad)} (report in manifest.json)")
        return m
    finally:
        bar.close()
        if not keep:
            shutil.rmtree(tmp, ignore_errors=True)


def byte_report(root: Path, fp32: dict) -> dict:
    dec = weight_bytes(root / "decoder.onnx")
    vis = weight_bytes(root / "vision.onnx")
    embed = (root / "embed_tokens.npy").stat().st_size
    embed_fp16 = np.load(root / "embed_tokens.npy", mmap_mode="r").size * 2
    llm_fp16 = fp32["total"] // 2 + embed_fp16
    return dict(decoder=dec, vision=vis, embed=embed, decoder_fp32=fp32["total"], llm_fp16=llm_fp16,
                llm=dec["total"] + embed, llm_ratio_vs_fp16=(dec["total"] + embed) / llm_fp16,
                quantized_ratio_vs_fp16=dec["quantized"] / dec["quantized_fp16"] if dec["quantized_fp16"] else None,
                files={p.name: p.stat().st_size for p in sorted(root.iterdir()) if p.is_file()})


def add_parser(sub) -> None:
    p = sub.add_parser("export", help="write an ONNX artifact for the torch-free deploy runtime")
    p.add_argument("--model", default="tiny-qwen2.5-vl", help="a preset name or a local checkpoint directory")
    p.add_argument("--reasoner", default="random:0", help="a trained reasoner directory or random:SEED")
    p.add_argument("--order", default="image_first", choices=["image_first", "prompt_first"])
    p.add_argument("--ablation", default=None, choices=["duplicate_image", "no_original", "no_mlp"])
    p.add_argument("--seed", type=int, default=0, help="weight seed of a preset")
    p.add_argument("--out", required=True, help="artifact directory to write")
    p.add_argument("--force", action="store_true", help="replace --out if it exists")
    p.add_argument("--quant", default="none", choices=QUANTS, help="LLM weights: fp32, int8 or int4")
    p.add_argument("--int4-block", type=int, default=32, help="MatMulNBits block size (int4 and 8-bit nbits)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--int4-sym", dest="int4_sym", action="store_true", default=True, help="symmetric blocks")
    g.add_argument("--int4-asym", dest="int4_sym", action="store_false", help="asymmetric blocks (zero points)")
    p.add_argument("--hqq", action="store_true", help="int4 with HQQ (half-quadratic) instead of round-to-nearest")
    p.add_argument("--int8-method", default="nbits", choices=["nbits", "dynamic"],
                   help="int8: 8-bit MatMulNBits (weight-only) or quantize_dynamic QInt8")
    p.add_argument("--vision-quant", default="none", choices=["none", "int8"])
    p.add_argument("--accuracy-level", type=int, default=None, choices=[0, 1, 2, 3, 4],
                   help="MatMulNBits compute type (4 = int8 activations on CPU: faster, less exact)")
    p.add_argument("--opset", type=int, default=17)
    p.add_argument("--exporter", default="torchscript", choices=EXPORTERS)
    p.add_argument("--max-dlogits", type=float, default=None, help="gate: max |dlogits| (fp32 default 1e-3)")
    p.add_argument("--max-rel-dlogits", type=float, default=None, help="gate: max relative L2 of the logits")
    p.add_argument("--min-agreement", type=float, default=None, help="gate: min greedy-token agreement")
    p.add_argument("--max-image-rel", type=float, default=None, help="gate: max image-embedding relative error")
    p.add_argument("--fixture-tokens", type=int, default=8, help="tokens decoded per validation fixture")
    p.add_argument("--json", action="store_true", help="print the validation report as JSON")
    p.set_defaults(func=cmd_export)


def cmd_export(args) -> int:
    cfg = ExportConfig(model=args.model, reasoner=args.reasoner, out=args.out, quant=args.quant,
                       int4_block=args.int4_block, int4_sym=args.int4_sym, hqq=args.hqq, int8_method=args.int8_method,
                       vision_quant=args.vision_quant, accuracy_level=args.accuracy_level, opset=args.opset,
                       exporter=args.exporter, order=args.order, ablation=args.ablation, seed=args.seed,
                       max_dlogits=args.max_dlogits, max_rel_dlogits=args.max_rel_dlogits,
                       min_agreement=args.min_agreement, max_image_rel=args.max_image_rel,
                       fixture_tokens=args.fixture_tokens, force=args.force)
    m = export_artifact(cfg)
    rep, b = m["validation"], m["quantization"]["bytes"]
    if args.json:
        print(json.dumps(dict(out=cfg.out, validation=rep, bytes=b)))
    else:
        print(f"{cfg.out}: {cfg.quant} LLM, {b['llm'] / 2**20:.2f} MiB LLM weights "
              f"({b['llm_ratio_vs_fp16']:.3f}x fp16), max |dlogits| {rep['max_dlogits']:.2e}, "
              f"token agreement {rep['token_agreement']:.3f}")
    return 0
