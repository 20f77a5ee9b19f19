"""What `edgevr export` is asked for, and the validation gate's thresholds per quantisation."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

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
# The default int8 export for CPU targets, from `python benchmarks/bench_int8.py` (benchmarks/results/int8_cpu.md,
# AMD EPYC, AVX2/FMA, no VNNI): quantize_dynamic on the LLM and the vision tower was the fastest variant whose fixture
# token agreement stayed 1.0; its weight type follows the exporting CPU's features (edgevr.hw.int8_weight_type: s8
# with VNNI, u8 without, where s8 saturates: agreement 0.75), said in one line and recorded in the manifest.
CPU_INT8_DEFAULT = dict(int8_method="dynamic", vision_quant="int8", accuracy_level=4)
FIXTURES = [((120, 90), "What is in front of the robot?"), ((90, 140), "Is it safe to walk to the left?")]
# A trained model's own gate (gate.json beside its weights, written by benchmarks/bench_mini_quant.py --write-gate):
# fixtures drawn from its task (synthetic scenes with their MCQ, default and hard alternating) and token-agreement
# floors calibrated on its answers. Random presets keep the noise FIXTURES and GATES.
SCENE_FIXTURES = dict(synth_seed=700, n=8, size=[320, 180])


def gate_file(model: str) -> Path | None:
    """gate.json in a shipped model's directory or a checkpoint directory; None for a random preset."""
    from edgevr.presets import MODELS_DIR, PRESETS, SHIPPED

    if model in PRESETS:
        return None
    return (MODELS_DIR / model if model in SHIPPED else Path(model)) / "gate.json"


def model_gate(model: str) -> dict:
    f = gate_file(model)
    if f is None or not f.is_file():
        return {}
    try:
        g = json.loads(f.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise EdgevrError(f"{f}: not a readable gate file ({e})") from None
    if not isinstance(g, dict):
        raise EdgevrError(f"{f}: expected a JSON object")
    return g


class GateFailed(EdgevrError):
    """The artifact does not reproduce the torch loop within the thresholds."""


@dataclass
class ExportConfig:
    model: str = "tiny-qwen2.5-vl"
    reasoner: str | None = "auto"
    out: str = "artifact"
    quant: str = "none"  # none | int8 | int4 (LLM weights)
    int4_block: int = 32
    int4_sym: bool = True
    hqq: bool = False
    # int8: nbits (8-bit MatMulNBits, weight-only) | dynamic (quantize_dynamic: int8 weights and activations);
    # None: CPU_INT8_DEFAULT, the fastest measured path at full token agreement (benchmarks/results/int8_cpu.md)
    int8_method: str | None = None
    # dynamic int8: the weights' integer type. s8 (QInt8) runs u8 x s8 products, which saturate in int16 on x86 CPUs
    # without VNNI (AVX2: vpmaddubsw); u8 (QUInt8) takes MLAS's u8 x u8 kernel, which does not. None: this CPU's pick
    # (edgevr.hw.int8_weight_type), its reason in int8_weight_reason.
    int8_weight_type: str | None = None
    int8_weight_reason: str = ""
    int8_reduce_range: bool = False  # dynamic int8: 7-bit weights (ORT's other remedy for the non-VNNI saturation)
    vision_quant: str = "auto"  # none | int8 | auto (int8 with --quant int8, as measured fastest; else none)
    accuracy_level: int | None = None  # MatMulNBits compute precision (None: ORT default; 8-bit nbits: 4, measured)
    opset: int = 17
    exporter: str = "torchscript"
    order: str = "image_first"
    pass2_layout: str = "user_turn"
    ablation: str | None = None
    seed: int = 0
    max_dlogits: float | None = None  # None: the GATES default for the quantisation
    max_rel_dlogits: float | None = None
    min_agreement: float | None = None
    max_image_rel: float | None = None
    fixture_tokens: int = 8
    decode_step: bool = True  # decoder_step.onnx beside decoder.onnx (edgevr.export.step), where it is exact
    native_decode: bool = True  # fp32: the manifest's native_decode section (edgevr.export.native), where it is exact
    force: bool = False

    def __post_init__(self):
        d = CPU_INT8_DEFAULT
        if self.int8_method is None:
            self.int8_method = d["int8_method"]
        if self.int8_weight_type is None:
            if self.int8_method == "dynamic":
                from edgevr.hw import int8_weight_type

                self.int8_weight_type, self.int8_weight_reason = int8_weight_type()
            else:
                self.int8_weight_type = "s8"
        if self.vision_quant == "auto":
            self.vision_quant = d["vision_quant"] if self.quant == "int8" else "none"

    def int8_accuracy_level(self) -> int | None:
        """MatMulNBits accuracy_level for this export: the explicit one, else 4 for 8-bit nbits (int8 dot products:
        measured 6x faster decoding than level 0 on an AVX2 CPU at the same token agreement), else ORT's default."""
        if self.accuracy_level is not None or self.quant != "int8":
            return self.accuracy_level
        return CPU_INT8_DEFAULT["accuracy_level"]

    def gate(self) -> dict:
        g = dict(GATES[self.quant])
        if self.vision_quant == "int8":
            g["max_image_rel"] = VISION_INT8_IMAGE_REL
        own = model_gate(self.model).get(self.quant, {})
        g.update({k: float(v) for k, v in own.items() if k in g})
        for k in g:
            if getattr(self, k) is not None:
                g[k] = getattr(self, k)
        return g
