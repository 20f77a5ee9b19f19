"""Names shared by the CLI, the runtimes, the trainer and the evaluation, defined once.

The modes, orders, pass-2 layouts and ablations belong to the sequence contract (edgevr.sequence) and are re-exported here;
the navigation step sizes belong to the simulator (edgevr.navsim.STEP_M, TURN_DEG). Torch-free.
"""

from edgevr.sequence import ABLATIONS, MODES, ORDERS, PASS2_LAYOUTS

# The model of run/eval/serve/Session/dora without --model: the trained model shipped in edgevr/models/
# (edgevr.presets.SHIPPED, training/mini/README.md), with its own trained reasoner (--reasoner auto).
DEFAULT_MODEL = "mini-social"
DTYPES = ("fp32", "bf16")
BACKENDS = ("torch", "onnx")
# quantised LLM weights for the torch backend: bitsandbytes, or torch's dynamic int8 (CPU); see edgevr.quant
TORCH_QUANTS = ("none", "bnb-int8", "bnb-nf4", "torch-int8")

ACTIONS = ("stay", "forward", "left", "right")  # navigation: the simulator's steps and the replies we parse

# The evaluation tasks and the summary key of each one's headline metric.
TASK_METRICS = {"intentions": "accuracy", "mementos": "mean_judge_score", "navigation": "mean_final_distance"}
TASKS = tuple(TASK_METRICS)

__all__ = ["ABLATIONS", "ACTIONS", "BACKENDS", "DEFAULT_MODEL", "DTYPES", "MODES", "ORDERS", "PASS2_LAYOUTS", "TASKS",
           "TASK_METRICS", "TORCH_QUANTS"]
