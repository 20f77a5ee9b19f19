"""The machine a report came from: a hardware fingerprint (what makes timings comparable) and the software
versions (what a comparison is usually about), kept apart."""

from __future__ import annotations

import hashlib
import json
import os
import platform
import subprocess
import sys
from pathlib import Path


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _mem_gb() -> float | None:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemTotal:"):
                    return round(int(line.split()[1]) / 2**20)
    except OSError:
        pass
    return None


def _gpu(device: str) -> str | None:
    if device != "cuda" or "torch" not in sys.modules:
        return None
    import torch

    return torch.cuda.get_device_name(0) if torch.cuda.is_available() else None


def fingerprint(device: str = "cpu") -> dict:
    """Hardware only: CPU model, logical/usable cores, memory (GB, rounded), architecture, GPU. `id` hashes it."""
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = os.cpu_count()
    hw = dict(cpu_model=_cpu_model(), cpus=os.cpu_count(), usable_cpus=usable, mem_gb=_mem_gb(),
              arch=platform.machine(), gpu=_gpu(device))
    hw["id"] = hashlib.sha256(json.dumps(hw, sort_keys=True).encode()).hexdigest()[:12]
    return hw


def software() -> dict:
    out = dict(python=platform.python_version(), platform=platform.platform())
    for mod in ("torch", "transformers", "onnxruntime"):
        m = sys.modules.get(mod)
        if m is not None:
            out[mod] = getattr(m, "__version__", None)
    try:
        root = Path(__file__).resolve().parents[2]
        out["edgevr_commit"] = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"],
                                              capture_output=True, text=True, timeout=5).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        out["edgevr_commit"] = None
    return out


SIMD = ("avx", "avx2", "fma", "f16c", "avx512f", "avx512bw", "avx512vl", "avx512_vnni", "avx_vnni", "avx512_bf16",
        "amx_tile", "amx_int8", "amx_bf16", "neon", "asimd", "sve")


def cpu_features() -> list[str]:
    """The vector features of this CPU that decide kernel speed (boxes differ day to day), from /proc/cpuinfo."""
    try:
        text = open("/proc/cpuinfo").read()
    except OSError:
        return []
    have = set()
    for line in text.splitlines():
        if line.startswith(("flags", "Features")):
            have |= set(line.split(":", 1)[1].split())
    return [f for f in SIMD if f in have]


def machine_info(device: str) -> dict:
    """The summary kept from the first version (report.py and older JSON readers use these keys)."""
    info = dict(platform=platform.platform(), processor=_cpu_model(), cpus=os.cpu_count(),
                python=platform.python_version(), cpu_features=cpu_features())
    if "torch" in sys.modules or device == "cuda":
        try:
            import torch

            info["torch"] = torch.__version__
            info["torch_threads"] = torch.get_num_threads()
            if device == "cuda":
                info["gpu"] = torch.cuda.get_device_name(0)
        except ImportError:
            pass
    return info


def process_age_s() -> float:
    """Seconds since this process started (its imports included), from /proc; 0.0 where /proc has no answer."""
    try:
        with open("/proc/self/stat") as f:
            start_ticks = float(f.read().rsplit(")", 1)[1].split()[19])
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        return max(0.0, uptime - start_ticks / os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError, IndexError):
        return 0.0
