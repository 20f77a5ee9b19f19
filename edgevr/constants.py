"""Names shared by the CLI, the runtimes, the trainer and the evaluation, defined once.

The modes, orders, pass-2 layouts and ablations belong to the sequence contract (edgevr.sequence) and are re-exported here;
the navigation step sizes belong to the simulator (edgevr.navsim.STEP_M, TURN_DEG). Torch-free.
"""

from edgevr.sequence import ABLATIONS, MODES, ORDERS, PASS2_LAYOUTS

# The model of run/eval/serve/Session/dora without --model: the trained model shipped in edgevr/models/
# (edgevr.presets.SHIPPED, training/mini/README.md), with its own trained reasoner (--reasoner auto).
DEFAULT_MODEL = "mini-social"
# Its int8 ONNX artifact, shipped too (edgevr/models/mini-social/onnx-int8, made by `edgevr export --model
# mini-social --quant int8`): what the base install (no torch) answers with when no --artifact is given.
SHIPPED_ARTIFACT = "onnx-int8"
DTYPES = ("fp32", "bf16")
# The frame cache of serve and the dora node (the service's main speed-up: a second question about a frame pays
# only its own text); --cache-mb 0 disables it.
DEFAULT_CACHE_MB = 256
BACKENDS = ("torch", "onnx")
# quantised LLM weights for the torch backend: bitsandbytes, or torch's dynamic int8 (CPU); see edgevr.quant
TORCH_QUANTS = ("none", "bnb-int8", "bnb-nf4", "torch-int8")
DECODES = ("eager", "compiled", "native")  # the torch decode step: transformers' forward, torch.compile, the fused kernel

ACTIONS = ("stay", "forward", "left", "right")  # navigation: the simulator's steps and the replies we parse

# The evaluation tasks and the summary key of each one's headline metric.
TASK_METRICS = {"intentions": "accuracy", "mementos": "mean_judge_score", "navigation": "mean_final_distance"}
TASKS = tuple(TASK_METRICS)

__all__ = ["ABLATIONS", "ACTIONS", "BACKENDS", "DEFAULT_CACHE_MB", "DEFAULT_MODEL", "DTYPES", "MODES", "ORDERS", "PASS2_LAYOUTS", "TASKS",
           "TASK_METRICS", "TORCH_QUANTS", "DECODES"]
