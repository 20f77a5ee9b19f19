"""Names shared by the bench modules (no torch here)."""

from __future__ import annotations

from dataclasses import dataclass, field

from edgevr.constants import MODES  # noqa: F401  (re-exported: the modes belong to the sequence contract)

SCHEMA_VERSION = 2
STAGES = ["preprocess", "layout", "vision", "pass1", "pass1_no_lora", "reasoner+reencode", "pass2", "decode",
          "constraint", "generate"]
SCHEMA = "+schema"  # --json-schema: "loop+schema" is loop constrained to the schema, interleaved with loop
PROMPT = "Which person wants the robot's attention, and how are they asking for it?"

# The paper's Table 3 (Qwen2.5-VL-7B on an RTX 3090): plain model vs the loop.
PAPER_TABLE3 = dict(source="Lightweight Visual Reasoning for Socially-Aware Robots, Table 3", gpu="RTX 3090",
                    model="Qwen2.5-VL-7B", baseline=dict(samples_per_s=4.24, memory_gb=15.9),
                    loop=dict(samples_per_s=1.27, memory_gb=16.32))


@dataclass
class BenchConfig:
    model: str = "small-qwen2.5-vl"
    modes: list = field(default_factory=lambda: ["baseline", "loop"])
    reasoner: str = "random:0"
    image_size: tuple = (640, 360)
    batch_size: int = 1
    dtype: str = "fp32"
    device: str = "cpu"
    warmup: int = 1
    reps: int | None = None  # None: rounds until every ratio's interval is within +-target (min/max rounds)
    min_rounds: int = 8
    max_rounds: int = 40
    target: float = 0.10
    max_seconds: float = 60.0  # the whole run: load, warm-up, rounds, FLOPs and memory (rounds use what is left)
    reference: str = "baseline"
    max_new_tokens: int = 8
    tau: float = 0.5
    backend: str = "torch"
    artifact: str | None = None
    memory: str = "auto"  # auto: a subprocess per mode on CPU, reset peak stats per mode on CUDA; inprocess; off
    noise_window_s: float = 1.0
    threads: int = 0  # torch / onnxruntime intra-op threads (0: the library's default)
    flops: bool = False  # count each mode's executed FLOPs (torch; a call per mode under a counter)
    hf_generate: bool = False  # also time transformers' generate on the plain prompt
    images: int = 1  # images per prompt
    pass2_layout: str | None = None  # None: user_turn (torch), the artifact's own (onnx)
    json_schema: str | None = None  # a JSON schema file: each mode is also run constrained to it (mode+schema)
    decode: str = "eager"  # torch: the decode step (EngineSpec.decode)


def engine_mode(mode: str) -> str:
    """The engine mode a bench row runs: "loop+schema" runs loop (constrained)."""
    return mode.removesuffix(SCHEMA)


def frames(n: int, size: tuple, seed: int = 0):
    """Synthetic social-scene frames from the built-in generator (the images the trainer and eval use)."""
    from edgevr.synth import generate

    return [s.image for s in generate(n, seed=seed, size=size)]


def samples(batch: int, images: int, size: tuple, seed: int = 0) -> list:
    """batch samples: a frame each, or (images > 1) a list of that many frames each."""
    f = frames(batch * images, size, seed)
    return f if images == 1 else [f[b * images:(b + 1) * images] for b in range(batch)]
