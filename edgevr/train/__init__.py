"""Training the reasoner (and LoRA): `edgevr train | sweep | merge`.

  config       TrainConfig, SweepConfig (every field is a flag)
  distributed  Dist, process-group setup, the hand-written gradient all-reduce
  data         records -> (image, Plan, answer ids); the global batch of each step and its shards
  model        what is trained (reasoner, LoRA, or LoRA alone: the plain+adapter control); autocast
  checkpoint   atomic checkpoints with exact resume; the trained reasoner directory; the control's merged model
  metrics      metrics.jsonl, validation loss, MCQ accuracy
  trainer      the training loop (Algorithm 1 on edgevr.loop.two_pass_loss)
  sweep        the learning-rate sweep and the merge of two reasoner directories
  plots        loss curves
  cli          the sub-commands
"""

from edgevr.train.config import SweepConfig, TrainConfig

# The torch side, imported when first used: `edgevr train --help` works in the base install (no torch).
_LAZY = {"Examples": "edgevr.train.data", **dict.fromkeys(("eval_loss", "mcq_accuracy", "row_losses"),
                                                          "edgevr.train.metrics"),
         **dict.fromkeys(("merge", "sweep"), "edgevr.train.sweep"),
         **dict.fromkeys(("train", "train_model"), "edgevr.train.trainer")}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

__all__ = ["Examples", "SweepConfig", "TrainConfig", "eval_loss", "mcq_accuracy", "merge", "row_losses", "sweep",
           "train", "train_model"]
