"""The child of memory.subprocess_peaks: `python -m edgevr.benchlib.memprobe CONFIG_JSON MODE` loads one mode's
engine in a fresh process, resets the peak RSS after loading, and prints one JSON line of its peaks."""

from __future__ import annotations

import json
import sys

from edgevr.benchlib import memory


def measure_mode(cfg, mode: str) -> dict:
    """In this (fresh) process: load, reset the peak, call once (a first call allocates at least what later ones
    do); MB."""
    from edgevr.benchlib.run import make_runners

    runners, _ = make_runners(cfg, [mode])
    loaded = memory.proc_status("VmRSS")
    load_peak = memory.peak_rss_mb()
    reset = memory.reset_hwm()
    runners[mode]()
    return dict(peak_rss_mb=memory.peak_rss_mb(), loaded_rss_mb=loaded, load_peak_rss_mb=load_peak, hwm_reset=reset,
                method="subprocess")


def main(argv=None) -> int:
    import os

    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
    from edgevr.benchlib.common import BenchConfig

    argv = sys.argv[1:] if argv is None else argv
    d = json.loads(argv[0])
    d["image_size"] = tuple(d["image_size"])
    cfg = BenchConfig(**d)
    print(json.dumps(measure_mode(cfg, argv[1])))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
