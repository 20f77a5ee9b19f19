"""What the CPU can do natively, read from /proc/cpuinfo (torch-free): the model name, the SIMD flags that decide
which reduced precision is fast (int8 dot products: avx512_vnni / avx_vnni / amx_int8; bf16: avx512_bf16 /
amx_bf16), and the one-line note `edgevr bench` prints when bf16 is asked for on a CPU that only emulates it.

Where to call it: `edgevr.bench` (or any runner) calls `bf16_note(device, dtype)` once before timing and, when it
returns a string, prints it on stderr and stores it in the JSON under "notes"."""

from __future__ import annotations

from pathlib import Path

INT8_FLAGS = ("avx512_vnni", "avx_vnni", "amx_int8", "avx512bw", "avx2")
BF16_FLAGS = ("avx512_bf16", "amx_bf16")
INTERESTING = ("avx2", "fma", "f16c", "avx512f", "avx512bw", "avx512_vnni", "avx_vnni", "avx512_bf16", "amx_bf16",
               "amx_int8", "amx_tile")


def cpu_info(path: str | Path = "/proc/cpuinfo") -> dict:
    """{'model': str, 'flags': [the flags of INTERESTING that are present], 'all_flags': set} (empty when the file is
    unreadable, e.g. not Linux)."""
    try:
        text = Path(path).read_text()
    except OSError:
        return dict(model="unknown", flags=[], all_flags=set())
    model, flags = "unknown", set()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key == "model name" and model == "unknown":
            model = value.strip()
        elif key in ("flags", "Features") and not flags:
            flags = set(value.split())
    return dict(model=model, flags=[f for f in INTERESTING if f in flags], all_flags=flags)


def native_bf16(info: dict | None = None) -> bool:
    """True when the CPU has bf16 arithmetic (avx512_bf16 or AMX); otherwise torch runs bf16 GEMMs emulated."""
    info = cpu_info() if info is None else info
    return any(f in info["all_flags"] for f in BF16_FLAGS)


def bf16_note(device: str, dtype: str, info: dict | None = None) -> str | None:
    """One line when bf16 is requested on a CPU without native bf16, else None. GPUs are not judged here."""
    if dtype != "bf16" or str(device).split(":")[0] != "cpu":
        return None
    info = cpu_info() if info is None else info
    if native_bf16(info):
        return None
    have = ", ".join(info["flags"]) or "no SIMD flags read"
    return (f"note: bf16 on this CPU ({info['model']}; {have}) has no avx512_bf16/amx_bf16, so it runs emulated and "
            f"is slower than fp32; use --dtype fp32 (or an int8 export) on this machine")
