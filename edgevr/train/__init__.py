"""Training the reasoner (and LoRA): `edgevr train | sweep | merge`.

  config       TrainConfig, SweepConfig (every field is a flag)
  distributed  Dist, process-group setup, the hand-written gradient all-reduce
  data         records -> (image, Plan, answer ids); the global batch of each step and its shards
  model        what is trained (reasoner, LoRA) on the frozen backbone; autocast
  checkpoint   atomic checkpoints with exact resume; the trained reasoner directory
  metrics      metrics.jsonl, validation loss, MCQ accuracy
  trainer      the training loop (Algorithm 1 on edgevr.loop.two_pass_loss)
  sweep        the learning-rate sweep and the merge of two reasoner directories
  plots        loss curves
  cli          the sub-commands
"""

from edgevr.train.config import SweepConfig, TrainConfig
from edgevr.train.data import Examples
from edgevr.train.metrics import eval_loss, mcq_accuracy, row_losses
from edgevr.train.sweep import merge, sweep
from edgevr.train.trainer import train, train_model

__all__ = ["Examples", "SweepConfig", "TrainConfig", "eval_loss", "mcq_accuracy", "merge", "row_losses", "sweep",
           "train", "train_model"]
