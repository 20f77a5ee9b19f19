"""The parts of `edgevr bench` (the command and its public helpers are in edgevr.bench): common (names,
config), stats, measure (interleaving), noise, trace, compare, flops, memory, env (machine fingerprint), run
(the backends and the report), cli (the command line). Only cli/common/stats/noise/trace/compare/env import
without torch."""
