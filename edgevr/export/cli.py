"""`edgevr export`'s flags and command."""

from __future__ import annotations

import json
import sys

from edgevr.cliargs import POSITIVE, SEED, UNIT, Range, out_dir
from edgevr.export.config import EXPORTERS, QUANTS, ExportConfig


def add_parser(sub) -> None:
    p = sub.add_parser("export", help="write an ONNX artifact for the torch-free deploy runtime")
    p.add_argument("--model", default="tiny-qwen2.5-vl", help="a preset name or a local checkpoint directory")
    p.add_argument("--reasoner", default="auto", help="a trained reasoner directory, random:SEED, or auto (random:0 for a random preset only)")
    p.add_argument("--order", default="image_first", choices=["image_first", "prompt_first"])
    p.add_argument("--pass2-layout", default="user_turn", choices=["user_turn", "suffix"],
                   help="pass 2's layout, recorded in the manifest (the deploy runtime runs it)")
    p.add_argument("--ablation", default=None, choices=["duplicate_image", "no_original", "no_mlp"])
    p.add_argument("--seed", type=SEED, default=0, help="weight seed of a preset")
    p.add_argument("--out", required=True, type=out_dir, help="artifact directory to write")
    p.add_argument("--force", action="store_true", help="replace --out if it exists")
    p.add_argument("--quant", default="none", choices=QUANTS, help="LLM weights: fp32, int8 or int4")
    p.add_argument("--int4-block", type=Range(int, 16, 4096), default=32, help="MatMulNBits block size (int4 and 8-bit nbits)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--int4-sym", dest="int4_sym", action="store_true", default=True, help="symmetric blocks")
    g.add_argument("--int4-asym", dest="int4_sym", action="store_false", help="asymmetric blocks (zero points)")
    p.add_argument("--hqq", action="store_true", help="int4 with HQQ (half-quadratic) instead of round-to-nearest")
    p.add_argument("--int8-method", default=None, choices=["nbits", "dynamic"],
                   help="int8: 8-bit MatMulNBits (weight-only) or quantize_dynamic (default: dynamic, the fastest "
                        "measured on CPU)")
    p.add_argument("--int8-weight-type", default=None, choices=["s8", "u8"],
                   help="dynamic int8 weights (default: by this CPU's features, edgevr.hw.int8_weight_type: s8 "
                        "with VNNI/AMX, u8 without, where s8 products saturate)")
    p.add_argument("--vision-quant", default="auto", choices=["auto", "none", "int8"],
                   help="vision tower weights (auto: int8 with --quant int8, else none)")
    p.add_argument("--accuracy-level", type=int, default=None, choices=[0, 1, 2, 3, 4],
                   help="MatMulNBits compute type (4 = int8 activations on CPU: faster, less exact)")
    p.add_argument("--opset", type=Range(int, 14, 20), default=17,
                   help="ONNX opset (the torchscript exporter goes up to 20; dynamo uses at least 18)")
    p.add_argument("--exporter", default="torchscript", choices=EXPORTERS)
    p.add_argument("--max-dlogits", type=POSITIVE, default=None, help="gate: max |dlogits| (fp32 default 1e-3)")
    p.add_argument("--max-rel-dlogits", type=POSITIVE, default=None, help="gate: max relative L2 of the logits")
    p.add_argument("--min-agreement", type=UNIT, default=None, help="gate: min greedy-token agreement")
    p.add_argument("--max-image-rel", type=POSITIVE, default=None, help="gate: max image-embedding relative error")
    p.add_argument("--fixture-tokens", type=Range(int, 1, 4096), default=8, help="tokens decoded per validation fixture")
    p.add_argument("--no-native-decode", dest="native_decode", action="store_false",
                   help="fp32: no native_decode section (the runtime then decodes on ORT's graphs, not on the "
                        "hand-fused kernel)")
    p.add_argument("--no-decode-step", dest="decode_step", action="store_false",
                   help="no decoder_step.onnx (the in-place decode step): decode on decoder.onnx, and hold the "
                        "decoder's weights once in RAM instead of twice (each ORT session keeps its own copy)")
    p.add_argument("--json", action="store_true", help="print the validation report as JSON")
    p.set_defaults(func=cmd_export)


def cmd_export(args) -> int:
    cfg = ExportConfig(model=args.model, reasoner=args.reasoner, out=args.out, quant=args.quant,
                       int4_block=args.int4_block, int4_sym=args.int4_sym, hqq=args.hqq, int8_method=args.int8_method,
                       int8_weight_type=args.int8_weight_type,
                       vision_quant=args.vision_quant, accuracy_level=args.accuracy_level, opset=args.opset,
                       exporter=args.exporter, order=args.order, pass2_layout=args.pass2_layout,
                       ablation=args.ablation, seed=args.seed,
                       max_dlogits=args.max_dlogits, max_rel_dlogits=args.max_rel_dlogits,
                       min_agreement=args.min_agreement, max_image_rel=args.max_image_rel,
                       fixture_tokens=args.fixture_tokens, decode_step=args.decode_step, force=args.force,
                       native_decode=args.native_decode)
    if cfg.quant == "int8" and cfg.int8_weight_reason:
        print(f"edgevr export: int8 {cfg.int8_weight_reason} (--int8-weight-type to choose)", file=sys.stderr)
    from edgevr.export import export_artifact

    m = export_artifact(cfg, progress=sys.stderr.isatty())  # the bar on a terminal; a log gets the result lines
    rep, b = m["validation"], m["quantization"]["bytes"]
    if args.json:
        print(json.dumps(dict(out=cfg.out, validation=rep, bytes=b)))
    else:
        print(f"{cfg.out}: {cfg.quant} LLM, {b['llm'] / 2**20:.2f} MiB LLM weights "
              f"({b['llm_ratio_vs_fp16']:.3f}x fp16), max |dlogits| {rep['max_dlogits']:.2e}, "
              f"token agreement {rep['token_agreement']:.3f}")
    return 0
