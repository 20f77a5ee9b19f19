"""The decode-step graph at run time (edgevr.export.step): KV buffers it writes in place, and its session.

The engine's prefill keeps decoder.onnx and its dict of arrays; the first step copies that cache once into
KvBuffers (headroom for the tokens to come), and every step after binds each past_* input and its present_* output
to the same buffer, so GroupQueryAttention writes one column and copies nothing. A KvBuffers is mutable: fork()
copies it, and view() (what prefill and crop take) is the dict of its first n columns, which later steps never
write."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort

HEADROOM = 256  # columns allocated beyond the cache at conversion (and growth doubles)


class KvBuffers:
    def __init__(self, bufs: dict[str, np.ndarray], n: int):
        self.bufs, self.n = bufs, n
        self.io = None  # the session's binding to these buffers, made at the first step

    @classmethod
    def of(cls, cache, capacity: int | None = None) -> KvBuffers:
        """cache itself if it is a KvBuffers, else its copy into buffers of `capacity` columns (n + HEADROOM)."""
        if isinstance(cache, KvBuffers):
            return cache
        n = next(iter(cache.values())).shape[2]
        capacity = max(capacity or n + HEADROOM, n)
        kv = cls({k: _alloc(v.shape[:2] + (capacity,) + v.shape[3:]) for k, v in cache.items()}, n)
        for k, v in cache.items():
            kv.bufs[k][:, :, :n] = v
        return kv

    @property
    def capacity(self) -> int:
        return next(iter(self.bufs.values())).shape[2]

    def view(self) -> dict[str, np.ndarray]:
        return {k: v[:, :, :self.n] for k, v in self.bufs.items()}

    def fork(self) -> KvBuffers:
        return KvBuffers.of(self.view(), self.capacity)

    def reserve(self, need: int) -> None:
        if need > self.capacity:
            grown = KvBuffers.of(self.view(), max(need, 2 * self.capacity))
            self.bufs, self.io = grown.bufs, None

    def nbytes(self) -> int:
        return sum(v.nbytes for v in self.bufs.values())


def as_dict(cache):
    """The old path's cache (a dict of arrays) for a cache of either kind."""
    return cache.view() if isinstance(cache, KvBuffers) else cache


def _alloc(shape) -> np.ndarray:
    return np.zeros(shape, dtype=np.float32)


class StepGraph:
    """decoder_step.onnx on the CPU. One I/O binding per KvBuffers: the KV buffers and four small host arrays
    (embedding, positions, seqlens_k, total length) are bound by address once; a step writes those arrays and runs."""

    def __init__(self, path: Path, opts: ort.SessionOptions, providers: list[str]):
        self.sess = ort.InferenceSession(str(path), opts, providers=providers)
        self.inputs = {i.name: i for i in self.sess.get_inputs()}
        self.kv_names = [n for n in self.inputs if n.startswith("past_")]
        self.vocab = self.sess.get_outputs()[0].shape[-1]

    def step(self, x: np.ndarray, pos: np.ndarray, cache) -> tuple[np.ndarray, KvBuffers]:
        kv = KvBuffers.of(cache)
        kv.reserve(kv.n + 1)
        if kv.io is None:
            kv.io = self._bind(kv, x.shape, pos.shape)
        io, host = kv.io
        host["inputs_embeds"][...] = x
        host["position_ids"][...] = pos
        host["seqlens_k"][0] = kv.n
        host["total_sequence_length"][...] = kv.n + 1
        self.sess.run_with_iobinding(io)
        kv.n += 1
        return host["logits"].copy(), kv

    def _bind(self, kv: KvBuffers, x_shape, pos_shape):
        host = dict(inputs_embeds=np.zeros(x_shape, np.float32), position_ids=np.zeros(pos_shape, np.int64),
                    seqlens_k=np.zeros(1, np.int32), total_sequence_length=np.zeros((), np.int32),
                    logits=np.zeros((1, self.vocab), np.float32))
        io = self.sess.io_binding()
        for name, a in host.items():
            bind = io.bind_output if name == "logits" else io.bind_input
            bind(name, "cpu", 0, a.dtype, list(a.shape), a.ctypes.data)
        for name in self.kv_names:
            buf = kv.bufs[name]
            io.bind_input(name, "cpu", 0, np.float32, list(buf.shape), buf.ctypes.data)
            io.bind_output(name.replace("past_", "present_", 1), "cpu", 0, np.float32, list(buf.shape),
                           buf.ctypes.data)
        return io, host


def open_step(root: Path, manifest: dict, providers: list[str], threads: int = 0) -> StepGraph | None:
    """The artifact's step graph on a CPU session, or None: no decoder_step.onnx, or CUDA (the old path). Its
    weights are read from decoder.onnx.data, which decoder.onnx reads too (or, exported before that, from the
    graph itself); each session still holds its own prepacked copy (benchmarks/bench_decode_step.py --sharing)."""
    name = (manifest.get("decode_step") or {}).get("file")
    if not name or Path(name).name != name or providers[0] != "CPUExecutionProvider":
        return None
    return StepGraph(Path(root) / name, session_options(threads), providers)


def session_options(threads: int = 0) -> ort.SessionOptions:
    """The runtime's session options (both decoder graphs, the vision graph)."""
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # masked softmax scores underflow to denormals, which this class of CPU handles ~6x slower; flushing
    # them changes attention weights of ~1e-45 only (the export gate's logits/tokens are unaffected)
    opts.add_session_config_entry("session.set_denormal_as_zero", "1")
    # the pool stops spinning when a run ends: spinning on into the next session's run or the native decode
    # kernel's OpenMP threads takes their cores (benchmarks/RESULTS.md, "The same kernel in the torch-free runtime")
    opts.add_session_config_entry("session.force_spinning_stop", "1")
    if threads:
        opts.intra_op_num_threads = threads
    return opts
