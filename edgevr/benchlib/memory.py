"""Peak memory per mode, measured so one mode's allocations do not hide another's.

CPU: a fresh subprocess per mode (`python -m edgevr.benchlib.memprobe CONFIG_JSON MODE`) loads the engine, resets
its peak RSS (VmHWM, via /proc/self/clear_refs) after loading, runs one call, and
reports the peak during the calls and the RSS after loading. CUDA: in-process, the allocator's peak is reset
before each mode's call and torch.cuda.max_memory_allocated read after it."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import asdict


def proc_status(key: str) -> float | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def reset_hwm() -> bool:
    """Linux: writing 5 to clear_refs resets this process's peak RSS to its current RSS."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def peak_rss_mb() -> float | None:
    v = proc_status("VmHWM")
    if v is None:
        import resource

        v = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return v


def cuda_peak(call) -> float:
    import torch

    torch.cuda.synchronize()
    torch.cuda.empty_cache()
    torch.cuda.reset_peak_memory_stats()
    call()
    torch.cuda.synchronize()
    return torch.cuda.max_memory_allocated() / 2**20


def subprocess_peaks(cfg, modes: list[str], timeout: float = 600) -> dict:
    return start_peaks(cfg, modes)(timeout)


def start_peaks(cfg, modes: list[str]):
    """Starts one fresh process per mode (memprobe), all at once, and returns collect(timeout) -> {mode: peaks}.
    A peak RSS does not depend on how fast its child ran, so the children need not wait for each other, nor for
    work the caller does meanwhile that is not timed."""
    conf = json.dumps(asdict(cfg))
    procs = {m: subprocess.Popen([sys.executable, "-m", "edgevr.benchlib.memprobe", conf, m], stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True) for m in modes}

    def collect(timeout: float = 600) -> dict:
        out = {}
        for m, p in procs.items():
            try:
                stdout, stderr = p.communicate(timeout=timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                stdout, stderr = p.communicate()
            lines = [ln for ln in stdout.splitlines() if ln.startswith("{")]
            if p.returncode != 0 or not lines:
                tail = (stderr.strip().splitlines() or ["no output"])[-1]
                out[m] = dict(error=f"memory subprocess for {m} failed (exit {p.returncode}): {tail}")
            else:
                out[m] = json.loads(lines[-1])
        return out

    return collect
