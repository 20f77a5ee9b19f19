"""The settings of `edgevr train` and `edgevr sweep`; every field is also a flag (edgevr.cliargs)."""

from __future__ import annotations

from dataclasses import dataclass, field

from edgevr.cliargs import (BIG, DROPOUT, NONNEG, NONNEG_INT, POSITIVE, POSITIVE_INT, SEED, TOKENS, UNIT, Range, arg,
                            out_dir, size_text)
from edgevr.constants import DTYPES, ORDERS, PASS2_LAYOUTS


def _f(default, help: str | None = None, type=None, choices=None):
    return field(default=default, metadata=arg(help, type=type, choices=choices))


@dataclass
class TrainConfig:
    model: str = _f("tiny-qwen2.5-vl", "preset name or local checkpoint directory")
    data: str = _f("synthetic", "JSONL file(s), comma-separated, or synthetic")
    out: str = _f("runs/train", "run directory", out_dir)
    val_data: str | None = _f(None, "JSONL for the validation loss (synthetic: OUT/data/val.jsonl)")
    image_root: str | None = _f(None, "image folder of the JSONL rows (default: the JSONL's folder)")
    stage: int = _f(1, "1 = reasoner only, 2 = reasoner + LoRA (--plain-adapter: LoRA alone)", choices=(1, 2))
    lr: float = _f(1e-4, type=POSITIVE)
    steps: int = _f(0, "optimizer steps; 0 = derive from --epochs", NONNEG_INT)
    epochs: float = _f(1.0, type=POSITIVE)
    batch_size: int = _f(4, "micro-batch per process", Range(int, 1, 1 << 16))
    grad_accum: int = _f(1, type=Range(int, 1, 1 << 16))
    warmup: float = _f(0.03, "fraction of the steps (< 1) or a step count (>= 1)", NONNEG)
    weight_decay: float = _f(0.0, type=NONNEG)
    max_grad_norm: float = _f(1.0, type=POSITIVE)
    image_height: int = _f(360, "frames resized to this height, aspect kept (0 = as stored)", Range(int, 0, 8192))
    max_answer_tokens: int = _f(256, type=TOKENS)
    order: str = _f("image_first", choices=ORDERS)
    pass2_layout: str = _f("user_turn", "pass 2's layout: both images in the user turn, or the re-encoded one "
                           "after the assistant cue (suffix)", choices=PASS2_LAYOUTS)
    dtype: str = _f("fp32", "backbone weights; the reasoner's master weights are always fp32", choices=DTYPES)
    amp: str = _f("auto", "auto (bf16 autocast on GPUs that support it), bf16 or off", choices=("auto", "bf16", "off"))
    reasoner_dropout: float = _f(0.1, type=DROPOUT)
    no_mlp: bool = _f(False, "the no-MLP ablation's reasoner: the unmerger alone (eval/ablate --ablation no_mlp)")
    self_hint: bool = _f(False, "the self-hint control's reasoner: fed each image's own encoding instead of the "
                         "LLM's states (eval/ablate --ablation self_hint)")
    plain_adapter: bool = _f(False, "the plain+adapter control: LoRA alone on the plain model's one-pass loss (no "
                             "reasoner, no second pass), saved merged into OUT/model (a checkpoint directory --model "
                             "loads)")
    lora_rank: int = _f(8, type=Range(int, 1, 4096))
    lora_alpha: int = _f(32, type=Range(int, 1, 1 << 16))
    lora_dropout: float = _f(0.05, type=DROPOUT)
    seed: int = _f(0, "reasoner init, data order, dropout", SEED)
    model_seed: int = _f(0, "weights of a random preset (must match `edgevr run --seed`)", SEED)
    save_every: int = _f(0, "checkpoint every N steps (0 = only at the end)", NONNEG_INT)
    keep: int = _f(2, "checkpoints kept (0 = all)", NONNEG_INT)
    resume: bool = _f(False, "continue from the newest checkpoint in OUT")
    log_every: int = _f(1, type=POSITIVE_INT)
    hint_warn: float = _f(1.0, "warn when hint norm / patch-embedding norm exceeds this", POSITIVE)
    hint_max: float = _f(0.0, "bound the hint: penalise hint/patch norm ratios above this (0 = no bound)", NONNEG)
    hint_weight: float = _f(1.0, "weight of the bounded hint's penalty (--hint-max)", NONNEG)
    skip_bad: bool = _f(False, "skip and count bad rows (unparsable, missing or undecodable images) instead of stopping")
    synth_n: int = _f(500, type=Range(int, 10, 10 ** 7))
    synth_size: str = _f("640x360", "WIDTHxHEIGHT of the synthetic frames", size_text)
    synth_seed: int = _f(0, type=SEED)
    val_batches: int = _f(0, "validation batches (0 = the whole validation file)", NONNEG_INT)
    mcq_eval: int = _f(0, "MCQ accuracy on this many validation rows (intentions format) at the end", NONNEG_INT)
    mcq_data: str | None = _f(None, "intentions-format JSONL the MCQ accuracy reads (default: --val-data)")
    mcq_tokens: int = _f(16, "answer tokens decoded per MCQ row (the behaviour phrase and its letter)", TOKENS)
    progress: bool = _f(True, "progress bar on stderr")
    max_bad_steps: int = _f(3, "stop after this many consecutive steps with a non-finite loss or gradient (each "
                               "is skipped)", Range(int, 1, BIG))


@dataclass
class SweepConfig:
    n_lrs: int = _f(7, "learning rates, log-spaced in [lr_min, lr_max]", Range(int, 1, 1000))
    lr_min: float = _f(1e-5, type=POSITIVE)
    lr_max: float = _f(1e-2, type=POSITIVE)
    top: int = _f(2, "runs merged", Range(int, 1, 1000))
    alpha: float = _f(0.5, "merge weight of the best run", UNIT)
    score: str = _f("val_loss", "val_loss (lower is better) or mcq (higher is better; ties by val loss)", choices=("val_loss", "mcq"))
