"""`edgevr eval`: the paper's three robotics tasks, greedy decoding everywhere.

  config       EvalConfig (every field is a flag), default run directory
  task         the Task protocol, Item / Context / BadSample, per-sample helpers
  intentions   4-option multiple choice over a social scene (accuracy)
  mementos     frame sequence -> description, judged 1-5 and by text overlap
  navigation   object-goal navigation in navsim / habitat (final distance)
  synthetic    `--data synthetic` data of intentions and mementos
  engines      torch Engine or onnx DeployEngine for a config
  records      records.jsonl and config.json of a run directory
  runner       run_eval (resumable), summary, one-line format
  cli          the sub-command

A run directory (--out) holds config.json (the settings, checked by --resume), records.jsonl (one object per
sample, per episode for navigation; appended and flushed one by one, so Ctrl-C keeps what is done and --resume
continues; without --resume it starts afresh), summary.json (the metrics over this run's records, also written
to --json PATH) and data/ (generated data for --data synthetic).
"""

from edgevr.eval.config import EvalConfig
from edgevr.eval.engines import torch_engine
from edgevr.eval.runner import check_config, format_summary, run_eval
from edgevr.eval.synthetic import synthetic_intentions, synthetic_mementos

__all__ = ["EvalConfig", "check_config", "format_summary", "run_eval", "synthetic_intentions", "synthetic_mementos",
           "torch_engine"]
