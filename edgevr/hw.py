"""What the CPU can do natively, read from /proc/cpuinfo (torch-free): the model name, the SIMD flags that decide
which reduced precision is fast (int8 dot products: avx512_vnni / avx_vnni / amx_int8; bf16: avx512_bf16 /
amx_bf16), and the one-line note `edgevr bench` prints when bf16 is asked for on a CPU that only emulates it.

Where to call it: `edgevr.bench` (or any runner) calls `bf16_note(device, dtype)` once before timing and, when it
returns a string, prints it on stderr and stores it in the JSON under "notes"."""

from __future__ import annotations

from pathlib import Path

INT8_FLAGS = ("avx512_vnni", "avx_vnni", "amx_int8", "avx512bw", "avx2")
INT8_DOT_FLAGS = ("avx512_vnni", "avx_vnni", "amx_int8")  # u8 x s8 dot products without int16 saturation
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


def int8_weight_type(info: dict | None = None) -> tuple[str, str]:
    """(weight type, why) of the dynamic int8 export that is fast and exact on this CPU. With VNNI / AMX the u8 x s8
    products are native: s8 weights (one ORT MatMul at the 7B MLP shape, 2 threads, a VNNI box: 0.25x fp32 at M=1,
    where u8 weights gave 0.51x). Without them (AVX2: vpmaddubsw) u8 x s8 saturates in int16 (token agreement 0.75
    on the fixtures), and MLAS's u8 x u8 kernel does not: u8 weights."""
    info = cpu_info() if info is None else info
    have = [f for f in INT8_DOT_FLAGS if f in info["all_flags"]]
    if have:
        return "s8", f"s8 weights: this CPU has {have[0]} (native u8 x s8 dot products)"
    return "u8", ("u8 weights: this CPU has no " + "/".join(INT8_DOT_FLAGS)
                  + " (s8 weights would saturate in int16 products)")


def int8_artifact_note(weight_type: str | None, info: dict | None = None) -> tuple[str, bool] | None:
    """(one line, whether it changes answers) when a dynamic-int8 artifact's weight type is the wrong one for this
    CPU, else None."""
    if weight_type not in ("s8", "u8"):
        return None
    best, why = int8_weight_type(info)
    if weight_type == best:
        return None
    info = cpu_info() if info is None else info
    if weight_type == "s8":
        return (f"note: this int8 artifact has s8 weights, which saturate on this CPU ({info['model']}; {why}): "
                f"answers can differ from its gate's; re-export with --int8-weight-type u8 for this machine"), True
    return (f"note: this int8 artifact has u8 weights; this CPU ({info['model']}) is faster with s8 ({why}): "
            f"re-export with --int8-weight-type s8 for this machine"), False
