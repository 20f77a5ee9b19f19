"""The settings of `edgevr train` and `edgevr sweep`; every field is also a flag (edgevr.cliargs)."""

from __future__ import annotations

from dataclasses import dataclass, field

from edgevr.cliargs import arg


def _f(default, help: str):
    return field(default=default, metadata=arg(help))


@dataclass
class TrainConfig:
    model: str = _f("tiny-qwen2.5-vl", "preset name or local checkpoint directory")
    data: str = _f("synthetic", "JSONL file(s), comma-separated, or synthetic")
    out: str = _f("runs/train", "run directory")
    val_data: str | None = _f(None, "JSONL for the validation loss (synthetic: OUT/data/val.jsonl)")
    image_root: str | None = _f(None, "image folder of the JSONL rows (default: the JSONL's folder)")
    stage: int = _f(1, "1 = reasoner only, 2 = reasoner + LoRA")
    lr: float = 1e-4
    steps: int = _f(0, "optimizer steps; 0 = derive from --epochs")
    epochs: float = 1.0
    batch_size: int = _f(4, "micro-batch per process")
    grad_accum: int = 1
    warmup: float = _f(0.03, "fraction of the steps (< 1) or a step count (>= 1)")
    weight_decay: float = 0.0
    max_grad_norm: float = 1.0
    image_height: int = _f(360, "frames resized to this height, aspect kept (0 = as stored)")
    max_answer_tokens: int = 256
    order: str = _f("image_first", "image_first or prompt_first")
    dtype: str = _f("fp32", "backbone weights, fp32 or bf16; the reasoner's master weights are always fp32")
    amp: str = _f("auto", "auto (bf16 autocast on GPUs that support it), bf16 or off")
    reasoner_dropout: float = 0.1
    lora_rank: int = 8
    lora_alpha: int = 32
    lora_dropout: float = 0.05
    seed: int = _f(0, "reasoner init, data order, dropout")
    model_seed: int = _f(0, "weights of a random preset (must match `edgevr run --seed`)")
    save_every: int = _f(0, "checkpoint every N steps (0 = only at the end)")
    keep: int = _f(2, "checkpoints kept (0 = all)")
    resume: bool = _f(False, "continue from the newest checkpoint in OUT")
    log_every: int = 1
    hint_warn: float = _f(1.0, "warn when hint norm / patch-embedding norm exceeds this")
    skip_bad: bool = _f(False, "skip and count bad rows instead of stopping")
    synth_n: int = 500
    synth_size: str = _f("640x360", "WIDTHxHEIGHT of the synthetic frames")
    synth_seed: int = 0
    val_batches: int = _f(0, "validation batches (0 = the whole validation file)")
    mcq_eval: int = _f(0, "MCQ accuracy on this many validation rows (intentions format) at the end")
    progress: bool = _f(True, "progress bar on stderr")


@dataclass
class SweepConfig:
    n_lrs: int = _f(7, "learning rates, log-spaced in [lr_min, lr_max]")
    lr_min: float = 1e-5
    lr_max: float = 1e-2
    top: int = _f(2, "runs merged")
    alpha: float = _f(0.5, "merge weight of the best run")
    score: str = _f("val_loss", "val_loss (lower is better) or mcq (higher is better; ties by val loss)")
