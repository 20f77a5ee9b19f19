"""The artifact's tables (token embeddings, reasoner weights, tokenizer, template, preprocessor) and its
manifest sections, from the backbone adapter."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from edgevr.deploy.artifact import FORMAT, MANIFEST_VERSION
from edgevr.export.config import ExportConfig
from edgevr.export.graphs import head_dim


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
                backbone=backbone_section(bb), order=cfg.order, pass2_layout=cfg.pass2_layout,
                ablation=cfg.ablation,
                reasoner=dict(asdict(reasoner.cfg)) if reasoner is not None else None,
                sequence=sequence_section(bb), preprocess=bb.preprocess_section(), files=files,
                opset=cfg.opset if cfg.exporter == "torchscript" else max(cfg.opset, 18), exporter=cfg.exporter,
                quantization=dict(llm=cfg.quant, vision=cfg.vision_quant, int4_block=cfg.int4_block,
                                  symmetric=cfg.int4_sym, hqq=cfg.hqq, int8_method=cfg.int8_method,
                                  int8_weight_type=cfg.int8_weight_type,
                                  **({"int8_weight_reason": cfg.int8_weight_reason} if cfg.int8_weight_reason else {}),
                                  accuracy_level=cfg.accuracy_level, bytes=sizes))
