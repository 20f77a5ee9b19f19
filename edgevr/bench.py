"""`edgevr bench`: a latency profiler people can trust (interleaved rounds, per-round ratios with 95 %
intervals, noise readings, traces, comparisons), FLOPs (executed, or at the public shapes on the meta device)
and per-mode peak memory.

The implementation lives in edgevr.benchlib (one module per concern); this module is the command's entry
point and the public names used elsewhere (count_flops, register_cpu_attention_flops, frames,
machine_info, ...)."""

from edgevr.benchlib.cli import add_parser, cmd_bench, plot, table  # noqa: F401
from edgevr.benchlib.common import (  # noqa: F401
    MODES, PAPER_TABLE3, PROMPT, SCHEMA_VERSION, STAGES, BenchConfig, frames)
from edgevr.benchlib.env import fingerprint, machine_info  # noqa: F401


def __getattr__(name):  # the torch-side helpers, imported on first use
    from edgevr.benchlib import flops, run

    for mod in (flops, run):
        if hasattr(mod, name):
            return getattr(mod, name)
    raise AttributeError(f"module 'edgevr.bench' has no attribute {name!r}")
