"""`edgevr export`: an artifact directory the torch-free runtime (edgevr.deploy) runs with onnxruntime.

vision.onnx   pixels (+ host-computed index tensors for Qwen's dynamic resolution) + an additive `hint` at the
              patch embeddings -> image embeddings at LLM width. Qwen/OneVision attention is rewritten as sdpa
              (Qwen's window blocks batched over host-computed padded windows), so one graph takes any grid.
decoder.onnx  inputs_embeds, position ids ((3, 1, T) for M-RoPE), bool attention mask(s), past KV -> last-token
              logits, final hidden states, present KV (the fast loop's pass-1 cache reuse, on ORT).
decoder_step.onnx  the decode step (T=1) on GroupQueryAttention writing the KV in place (edgevr.export.step),
              where it reproduces decoder.onnx; manifest.decode_step says which (file null: the old path). Both
              graphs then read their common weights (quantised too) from one file, decoder.onnx.data.
manifest.native_decode  fp32: where in decoder.onnx.data the hand-fused decode kernel finds each decoder weight
              (edgevr.export.native), checked against the torch step; the runtime then decodes on it, not on ORT.
embed_tokens.npy, reasoner.npz (the fused kernel's weights), tokenizer.json, chat_template.jinja,
preprocessor_config.json and manifest.json (dims, sequence strings, quantisation, sha256 of every file and the
validation report of the artifact against the torch loop).
"""

from __future__ import annotations

import json
import math
import shutil
import sys
import tempfile
from pathlib import Path

from edgevr.deploy.artifact import seal
from edgevr.errors import EdgevrError
from edgevr.export.config import EXPORTERS, FIXTURES, GATES, QUANTS, ExportConfig, GateFailed  # noqa: F401

# The torch/onnx side, imported when first used: `edgevr export --help` works in the base install (no torch).
_LAZY = {**dict.fromkeys(("check_gate", "fixture_image", "validate"), "edgevr.export.gate"),
         **dict.fromkeys(("export_decoder", "export_vision"), "edgevr.export.graphs"),
         **dict.fromkeys(("backbone_section", "manifest", "sequence_section", "write_tables"), "edgevr.export.manifest"),
         **dict.fromkeys(("byte_report", "quantize_graph", "weight_bytes"), "edgevr.export.quantize")}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def export_artifact(cfg: ExportConfig, bb=None, reasoner=None, progress: bool = True) -> dict:
    """Write cfg.out; returns the manifest. Raises GateFailed (after removing the partial directory for fp32,
    or keeping the artifact with its failing report for int8/int4)."""
    from tqdm import tqdm

    from edgevr.deploy.preprocess import build_processor
    from edgevr.export.gate import check_gate, fixture_image, validate
    from edgevr.export.graphs import export_decoder, export_vision
    from edgevr.export.manifest import manifest, write_tables
    from edgevr.export.quantize import byte_report, quantize_graph, weight_bytes
    from edgevr.export.native import export_native
    from edgevr.export.step import export_step_graph, share_weights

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
        reasoner = resolve_reasoner(spec, bb, no_mlp=cfg.ablation == "no_mlp", order=cfg.order)
    if reasoner is None and cfg.ablation != "duplicate_image":
        raise EdgevrError("export needs a reasoner: pass --reasoner DIR or random:SEED")
    if bb.peft_model is not None:  # the artifact has one decoder: it cannot run LoRA in pass 1 and not in pass 2
        raise EdgevrError("export: the reasoner comes with a LoRA adapter (lora/, pass 1 only), which the deploy "
                          "runtime cannot apply (one decoder serves both passes); export a stage-1 reasoner")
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
        step = export_step_graph(bb, tmp, cfg)
        bar.update(1)
        stage("tables")
        write_tables(bb, reasoner, tmp, cfg.quant)
        bar.update(1)
        stage("quantise")
        fp32 = weight_bytes(tmp / "decoder.onnx")
        if cfg.quant != "none":
            for graph in ["decoder.onnx"] + ([step["file"]] if step["file"] else []):
                quantize_graph(tmp / graph, 8 if cfg.quant == "int8" else 4, cfg)
        if step["file"]:
            step.update(share_weights(tmp))
        native = export_native(bb, tmp, cfg)
        if cfg.vision_quant == "int8":
            quantize_graph(tmp / "vision.onnx", 8, cfg)
        sizes = byte_report(tmp, fp32)
        bar.update(1)
        stage("validate")
        m = manifest(bb, reasoner, cfg, sizes)
        m["decode_step"], m["native_decode"] = step, native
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
        m = seal(tmp, m)  # sha256 of every file, manifest.json + manifest.sha256 (the manifest's own digest)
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
