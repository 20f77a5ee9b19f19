"""The artifact's native decode step (manifest `native_decode`, written by edgevr.export.native): the hand-fused
fp32 kernel (edgevr.decodepack) over views of decoder.onnx.data -- a transposed copy for the matrices the file holds
as (in, out) -- and the rope tables, torch-free. The runtime takes it instead of the ORT step graph on CPU."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from edgevr.decodepack import HAVE_KERNEL, Decoder, DecoderSpec, rope_tables
from edgevr.errors import EdgevrError


class NativeDecode:
    def __init__(self, decoder: Decoder, rope: dict, threads: int):
        self.decoder, self.rope, self.threads = decoder, rope, threads

    def step(self, x: np.ndarray, positions: np.ndarray, ks: list, vs: list, n: int, masks=None) -> np.ndarray:
        """x (B, d) embeddings; positions (B, 1) or (3, B, 1); ks/vs the layers' (B, Hkv, cap, D) buffers (column n
        written); masks None or (full, sliding). Returns (B, vocab) logits."""
        return self.decoder.step(x, rope_tables(positions, self.rope), ks, vs, n, masks, self.threads)


def _int(v, field: str, where: str, lo: int = 0) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise EdgevrError(f"{where}: native_decode.{field} must be an integer >= {lo}, got {v!r}")
    return v


def _rope(r, spec: DecoderSpec, where: str) -> dict:
    if not isinstance(r, dict) or "full_attention" not in r or not set(r) <= {"full_attention", "sliding_attention"}:
        raise EdgevrError(f"{where}: native_decode.rope must map full_attention (and sliding_attention) to a table")
    if any(spec.sliding) and "sliding_attention" not in r:
        raise EdgevrError(f"{where}: native_decode.rope has no sliding_attention table for the sliding layers")
    for t, e in r.items():
        inv, sec = (e.get("inv_freq"), e.get("mrope_section")) if isinstance(e, dict) else (None, None)
        if not isinstance(inv, list) or len(inv) != spec.D // 2 or not all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and abs(x) < 1e6 for x in inv):
            raise EdgevrError(f"{where}: native_decode.rope.{t}.inv_freq must be D/2 = {spec.D // 2} numbers")
        if sec is not None and (not isinstance(sec, list) or len(sec) != 3 or sum(sec) != spec.D // 2 or not all(
                isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in sec)):
            raise EdgevrError(f"{where}: native_decode.rope.{t}.mrope_section must be 3 counts summing to D/2")
        s = e.get("scaling", 1.0)
        if isinstance(s, bool) or not isinstance(s, (int, float)) or not 0 < s < 1e3:
            raise EdgevrError(f"{where}: native_decode.rope.{t}.scaling must be a positive number")
    return r


def open_native(root: Path, manifest: dict, providers: list[str], threads: int = 0) -> NativeDecode | None:
    """The artifact's native step, or None (no section, a reason instead of a file, CUDA, or edgevr._C without
    the kernel). A section that does not fit its file is one EdgevrError line."""
    sec = manifest.get("native_decode") or {}
    if not sec.get("file") or providers[0] != "CPUExecutionProvider" or not HAVE_KERNEL:
        return None
    where = f"artifact {root}"
    name = sec["file"]
    if not isinstance(name, str) or Path(name).name != name or not (Path(root) / name).is_file():
        raise EdgevrError(f"{where}: native_decode.file {name!r} is not a file of the artifact")
    spec = DecoderSpec.from_section(sec.get("spec"), where)
    rope = _rope(sec.get("rope"), spec, where)
    entries = sec.get("arrays")
    if not isinstance(entries, dict) or set(entries) != set(spec.names()):
        raise EdgevrError(f"{where}: native_decode.arrays must describe exactly the decoder's arrays")
    data = np.memmap(Path(root) / name, dtype=np.uint8, mode="r")
    arrays, applied = {}, set()
    for key in spec.names():
        e = entries[key]
        if not isinstance(e, dict) or not isinstance(e.get("shape"), list) or not isinstance(e.get("transposed"),
                                                                                            bool):
            raise EdgevrError(f"{where}: native_decode.arrays.{key} must give offset, shape and transposed")
        want = spec.shape(key)
        shape = tuple(_int(x, f"arrays.{key}.shape", where, 1) for x in e["shape"])
        if shape != (want[::-1] if e["transposed"] else want):
            raise EdgevrError(f"{where}: native_decode.arrays.{key} has shape {list(shape)}, the spec says {list(want)}")
        offset, size = _int(e.get("offset"), f"arrays.{key}.offset", where), 4 * int(np.prod(shape))
        if offset % 4 or offset + size > data.size:
            raise EdgevrError(f"{where}: native_decode.arrays.{key} (offset {offset}, {size} bytes) does not fit "
                              f"{name} ({data.size} bytes)")
        a = data[offset:offset + size].view(np.float32).reshape(shape)
        arrays[key] = np.ascontiguousarray(a.T) if e["transposed"] else a
        if e.get("offset_applied", False) is True:
            applied.add(key)
    return NativeDecode(Decoder(spec, arrays, frozenset(applied)), rope, threads)
