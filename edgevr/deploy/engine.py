"""The torch-free runtime on onnxruntime: the driver's backend protocol (edgevr.driver runs the loop) over the
artifact's vision and decoder graphs, the token-embedding table and the fused reasoner kernel. Batch 1."""

from __future__ import annotations

import contextlib
import logging
from pathlib import Path

import numpy as np
import onnxruntime as ort

from edgevr import index
from edgevr.deploy.artifact import artifact_layout, load_manifest
from edgevr.deploy.native import open_native
from edgevr.deploy.preprocess import Pixels, build_processor
from edgevr.deploy.step import KvBuffers, as_dict, open_step, session_options
from edgevr.deploy.text import Text
from edgevr.driver import Driver
from edgevr.errors import EdgevrError
from edgevr.framecache import FrameCache, Scope, bytes_digest, instance_token, total_bytes
from edgevr.loopengine import LoopEngine
from edgevr.sequence import Video



def providers_for(device: str) -> list[str]:
    have = ort.get_available_providers()
    if device == "cuda" and "CUDAExecutionProvider" not in have:
        raise EdgevrError("device cuda: onnxruntime has no CUDAExecutionProvider (install edgevr[gpu], which "
                          "replaces the onnxruntime package with onnxruntime-gpu)")
    if device in ("cuda", "auto") and "CUDAExecutionProvider" in have:
        return ["CUDAExecutionProvider", "CPUExecutionProvider"]
    if device not in ("cpu", "auto", "cuda"):
        raise EdgevrError(f"device {device!r}: use auto, cpu or cuda")
    return ["CPUExecutionProvider"]


class Graph:
    """One ONNX session. On CUDA, inputs/outputs go through I/O binding and the outputs named in
    `device_outputs` (the KV cache) stay on the GPU as OrtValues between calls."""

    def __init__(self, path: Path, providers: list[str], threads: int = 0):
        try:
            self.sess = ort.InferenceSession(str(path), session_options(threads), providers=providers)
        except Exception as e:  # onnxruntime raises its own exception types for invalid graphs
            raise EdgevrError(f"{path.name} could not be loaded by onnxruntime: {str(e).splitlines()[0]}") from None
        self.inputs = {i.name: i for i in self.sess.get_inputs()}
        self.outputs = [o.name for o in self.sess.get_outputs()]
        self.cuda = self.sess.get_providers()[0] == "CUDAExecutionProvider"

    def run(self, feeds: dict, device_outputs: tuple = ()) -> dict:
        unknown = set(feeds) - set(self.inputs)
        if unknown:
            raise EdgevrError(f"the graph takes no input {', '.join(sorted(unknown))} (artifact and runtime differ)")
        if not self.cuda:
            return dict(zip(self.outputs, self.sess.run(None, feeds)))
        io = self.sess.io_binding()
        for k, v in feeds.items():
            if isinstance(v, ort.OrtValue):
                io.bind_ortvalue_input(k, v)
            else:
                io.bind_cpu_input(k, np.ascontiguousarray(v))
        for name in self.outputs:
            io.bind_output(name, "cuda" if name in device_outputs else "cpu")
        self.sess.run_with_iobinding(io)
        return {n: (v if n in device_outputs else v.numpy()) for n, v in zip(self.outputs, io.get_outputs())}


def softmax_max(logits: np.ndarray) -> float:
    x = logits.astype(np.float64)
    e = np.exp(x - x.max())
    return float(e.max() / e.sum())


NATIVE_TOL = 1e-4  # the native step's first logits vs decoder.onnx's, relative to max(1, max |logit|)
_ORT_ITEMSIZE = {"tensor(float)": 4, "tensor(float16)": 2, "tensor(bfloat16)": 2, "tensor(int64)": 8}


class OnnxBackend:
    """edgevr.driver.Backend on the artifact's graphs, for one sample at a time."""

    has_lora = False

    def __init__(self, artifact: str | Path, device: str = "auto", threads: int = 0, check_hashes: bool = True,
                 backbone: str | None = None, kernel_threads: int = 0):
        self.root, self.kernel_threads = Path(artifact), kernel_threads
        self.manifest = m = load_manifest(artifact, backbone=backbone, check_hashes=check_hashes)
        files, self.bb = m["files"], m["backbone"]
        self.attn = index.AttentionSpec.from_section(self.bb)
        self.providers = providers_for(device)
        self.vision = Graph(self.root / files["vision"], self.providers, threads)
        self.decoder = Graph(self.root / files["decoder"], self.providers, threads)
        self.native = open_native(self.root, m, self.providers, kernel_threads or threads)  # the fused kernel
        self.native_failed: str | None = None  # why it is off, once it is (its first step is checked)
        self.native_checked = False
        # None: every step on decoder.onnx (the native step, where the artifact has it, replaces the step graph)
        self.step_graph = None if self.native else open_step(self.root, m, self.providers, threads)
        self.threads = threads
        self.embed_table = np.load(self.root / files["embed"], mmap_mode="r")
        self.reasoner = None
        if "reasoner" in files:  # absent for the duplicate_image ablation
            with np.load(self.root / files["reasoner"], allow_pickle=False) as f:
                self.reasoner = {k: np.ascontiguousarray(f[k], dtype=np.float32) for k in f.files}
            bad = sorted(k for k, v in self.reasoner.items() if not np.isfinite(v).all())
            if bad:
                raise EdgevrError(f"artifact {self.root}: {files['reasoner']} holds non-finite weights (NaN or inf) "
                                  f"in {', '.join(bad)}")
        _check_finite(self.embed_table, self.root / files["embed"])
        self.no_mlp = bool((m.get("reasoner") or {}).get("no_mlp", False))
        self._packed = None
        self.text = Text((self.root / files["tokenizer"]).read_text(), (self.root / files["chat_template"]).read_text(),
                         m["sequence"])
        self.text.check(int(self.bb["image_token_id"]))
        self.proc = build_processor(m["preprocess"])
        self.n_layers = int(self.bb["n_layers"])
        self.eos_ids = set(self.bb["eos_ids"])
        self.image_token_id = int(self.bb["image_token_id"])
        self.pad_id = 0
        self._check_dims()

    def _check_dims(self) -> None:
        d, v = self.bb["llm_width"], self.bb["vision_width"]
        got = dict(decoder=self.decoder.inputs["inputs_embeds"].shape[-1], embed=self.embed_table.shape[1],
                   vision=self.vision.inputs["hint"].shape[-1])
        want = dict(decoder=d, embed=d, vision=v)
        if self.reasoner is not None:
            got["reasoner"], want["reasoner"] = self.reasoner["wu"].shape[0], self.bb["slots"] * v
        pp = self.manifest["preprocess"]
        if "patch_size" in pp and "temporal_patch_size" in pp:  # flattened patches: channels x time x patch^2
            got["pixel values"] = self.vision.inputs["pixel_values"].shape[-1]
            want["pixel values"] = 3 * pp["temporal_patch_size"] * pp["patch_size"] ** 2
        bad = [f"{k} {got[k]} != {want[k]}" for k in want if isinstance(got[k], int) and got[k] != want[k]]
        if bad:
            raise EdgevrError(f"artifact {self.root}: files do not match the manifest's dims "
                              f"({'; '.join(bad)})")
        rank = len(self.decoder.inputs["position_ids"].shape)  # (3, B, L) for M-RoPE, (B, L) for 1-D positions
        if (rank == 3) != self.attn.mrope:
            raise EdgevrError(f"artifact {self.root}: backbone.mrope is {str(self.attn.mrope).lower()} but "
                              f"decoder.onnx takes rank-{rank} position_ids; re-export the artifact")

    # --- the protocol -------------------------------------------------------------------------------------------
    def sync(self) -> None:
        pass  # ORT's run returns when the work is done

    def has_reasoner(self) -> bool:
        return self.reasoner is not None

    def lora(self, on: bool):
        return contextlib.nullcontext()

    def preprocess(self, image):
        if isinstance(image, Video):
            raise EdgevrError("the onnx backend takes no video input (use --backend torch)")
        return self.proc(image)

    def positions(self, ids, mask, images):
        return self.attn.positions(ids, mask, self.image_token_id, [getattr(px, "grid", None) for px in images])

    def encode(self, images):
        return [self.encode_one(px) for px in images]

    def reencode(self, px, z):
        return self.encode_one(px, self.hint(z, px))

    def cat(self, embeds):
        return np.concatenate(embeds) if len(embeds) > 1 else embeds[0]

    def new_cache(self) -> dict:
        shape = (1, self.bb["n_kv_heads"], 0, self.bb["head_dim"])
        return {f"past_{kv}_{i}": np.zeros(shape, dtype=np.float32)
                for i in range(self.n_layers) for kv in ("key", "value")}

    def fork(self, cache: dict) -> dict:
        if isinstance(cache, KvBuffers):  # the step graph writes these in place
            return cache.fork()
        return dict(cache)  # the arrays are never written in place: each run returns new ones

    def crop(self, cache: dict, n: int) -> dict:
        cache = as_dict(cache)
        def head(v):
            if isinstance(v, np.ndarray):
                return v[:, :, :n]
            return ort.OrtValue.ortvalue_from_numpy(np.ascontiguousarray(v.numpy()[:, :, :n]), "cuda", 0)

        return {k: head(v) for k, v in cache.items()}

    def prefill(self, seq, start, stop, image_embeds, cache):
        if cache is None:
            cache = self.new_cache()
        cache = as_dict(cache)
        x = self.embed(seq.ids[0, start:stop], image_embeds)
        logits, hidden, cache = self._run(x, seq.positions[..., start:stop], cache, self._masks(seq, start, stop))
        return hidden, logits, cache

    def rows(self, hidden, b, rows):
        return hidden[b, rows]

    def host(self, logits):
        return [int(np.argmax(logits[0]))], [softmax_max(logits[0])]

    def mask(self, logits, allowed):
        return np.where(allowed, logits, -np.inf).astype(np.float32)

    def step(self, seq, tokens, cache):
        if self.native is not None:
            return self._native_step(seq, tokens, cache)
        if self.step_graph is not None and seq.mask.all():  # the step graph attends to every key (and the window)
            return self.step_graph.step(self.embed(np.asarray(tokens), None), seq.positions[..., -1:], cache)
        cache = as_dict(cache)
        masks = self.attn.decode_masks(seq.mask)
        logits, _, cache = self._run(self.embed(np.asarray(tokens), None), seq.positions[..., -1:], cache, masks)
        return logits, cache

    def nbytes(self, x) -> int:
        """Bytes held by an array, an OrtValue or a preprocessed image (a KV cache is a dict of arrays)."""
        if isinstance(x, np.ndarray):
            return x.nbytes
        if isinstance(x, Pixels):
            return total_bytes(x.feeds, self.nbytes)
        if isinstance(x, ort.OrtValue):
            return int(np.prod(x.shape())) * _ORT_ITEMSIZE[x.data_type()]
        if isinstance(x, KvBuffers):
            return x.nbytes()
        raise TypeError(f"OnnxBackend.nbytes: not one of this backend's values: {type(x).__name__}")

    def drop_native(self, why: str | None = None) -> None:
        """Decode on ORT's graphs (the step graph where the artifact has one) instead of the native kernel; why:
        the one line that says so (the note describe() carries)."""
        if self.native is not None:
            self.native = None
            self.step_graph = open_step(self.root, self.manifest, self.providers, self.threads)
        if why:
            self.native_failed = why
            logging.getLogger("edgevr").warning(f"edgevr: the native decode step is off: {why}")

    def decode_kind(self) -> str:
        """What decodes: native (the fused kernel), step_graph (decoder_step.onnx) or decoder (decoder.onnx)."""
        if self.native is not None:
            return "native"
        return "step_graph" if self.step_graph is not None else "decoder"

    def _native_step(self, seq, tokens, cache):
        kv = KvBuffers.of(cache)
        kv.reserve(kv.n + 1)
        x = self.embed(np.asarray(tokens), None)
        masks = None
        if not seq.mask.all() or self.attn.sliding_window:
            masks = self.attn.decode_masks(seq.mask)
        names = range(self.n_layers)
        logits = self.native.step(x[0], seq.positions[..., -1:], [kv.bufs[f"past_key_{i}"] for i in names],
                                  [kv.bufs[f"past_value_{i}"] for i in names], kv.n, masks)
        if self.native_checked:
            kv.n += 1
            return logits, kv
        self.native_checked = True  # the first step against decoder.onnx on the same cache (its first n columns)
        ref, new = self._run(x, seq.positions[..., -1:], kv.view(), self.attn.decode_masks(seq.mask))[::2]
        dev = float(np.abs(logits - ref).max()) / max(1.0, float(np.abs(ref).max()))
        if not dev <= NATIVE_TOL:
            self.drop_native(f"its first step differs from decoder.onnx by {dev:.2e} (relative)")
            return ref, new
        kv.n += 1
        return logits, kv

    # --- graphs -------------------------------------------------------------------------------------------------
    def _masks(self, seq, start: int, stop: int):
        return self.attn.prefill_masks(seq.ids, seq.mask, start, stop, self.image_token_id)

    def _run(self, x, pos, cache, masks):
        full, sliding = masks
        names = [f"present_{kv}_{i}" for i in range(self.n_layers) for kv in ("key", "value")]
        feeds = {"inputs_embeds": x, "position_ids": np.ascontiguousarray(pos), "attention_mask": full, **cache}
        if "sliding_mask" in self.decoder.inputs:
            feeds["sliding_mask"] = sliding
        out = self.decoder.run(feeds, device_outputs=tuple(names))
        new = {n.replace("present_", "past_"): out[n] for n in names}
        return out["logits"].astype(np.float32), out["hidden_states"], new

    def encode_one(self, px, hint: np.ndarray | None = None) -> np.ndarray:
        """Image embeddings (n_tokens, d), with `hint` (n_patches, vision_width) added at the patch embeddings."""
        if hint is None:
            hint = np.zeros((px.n_patches, self.bb["vision_width"]), dtype=np.float32)
        return self.vision.run({**px.feeds, "hint": hint})["image_embeds"]

    def hint(self, z: np.ndarray, px) -> np.ndarray:
        """r(z) unmerged onto the image's patches: (n_patches, vision_width)."""
        if self.reasoner is None:
            raise EdgevrError(f"artifact {self.root} has no reasoner (exported for the duplicate_image ablation)")
        pt, ps = self.proc.patch_map(px)
        zeros = np.zeros((px.n_patches, self.bb["vision_width"]), dtype=np.float32)
        z = np.ascontiguousarray(z, dtype=np.float32)
        pack = self._pack()
        if pack.device == "cuda":
            return pack.run(z, pt, ps, zeros)
        w = self.reasoner
        work = z.shape[0] * w["wu"].size + (0 if self.no_mlp else z.shape[0] * (w["w1"].size * 2 + w["w2"].size))
        threads = self.kernel_threads or (1 if work < 1 << 24 else 0)  # OpenMP start-up costs more than tiny work
        return pack.run(z, pt, ps, zeros, num_threads=threads)

    def _pack(self):
        """The reasoner's weights for the native kernel, checked (and on CUDA uploaded) once per engine."""
        if self._packed is None:
            from edgevr.kernels_np import PackedReasoner

            device = "cuda" if self.decoder.cuda and _have_cuda_kernel() else "cpu"
            self._packed = PackedReasoner(self.reasoner, device=device, no_mlp=self.no_mlp)
        return self._packed

    def embed(self, ids, image_embeds: np.ndarray | None) -> np.ndarray:
        ids = np.asarray(ids, dtype=np.int64)
        if ids.size:
            index.check_vocab(int(ids.min()), int(ids.max()), self.embed_table.shape[0])
        x = np.asarray(self.embed_table[ids], dtype=np.float32)
        if image_embeds is not None:
            at = np.flatnonzero(ids == self.image_token_id)
            x[at] = image_embeds[:len(at)]
        return x[None]


class DeployEngine(LoopEngine):
    """Answers with the loop on an artifact. Settings (order, ablation) come from the artifact's manifest. The
    graphs run batch 1: a batch is answered one sample at a time."""

    batch_rows = 1

    def __init__(self, artifact: str | Path, device: str = "auto", threads: int = 0, keep_logits: bool = False,
                 check_hashes: bool = True, backbone: str | None = None, kernel_threads: int = 0,
                 frame_cache: FrameCache | None = None, pass2_layout: str | None = None):
        """pass2_layout: None (the artifact's) or an explicit choice, which must be the artifact's."""
        self.backend = be = OnnxBackend(artifact, device, threads, check_hashes, backbone, kernel_threads)
        self.manifest, self.proc, self.keep_logits = be.manifest, be.proc, keep_logits
        self.order, self.ablation = self.manifest.get("order", "image_first"), self.manifest.get("ablation")
        self.pass2_layout = artifact_layout(self.manifest, pass2_layout)
        r = be.reasoner
        scope = Scope(instance_token(be), None if r is None else bytes_digest(
            (k, np.ascontiguousarray(v).tobytes()) for k, v in sorted(r.items())))
        self.driver = Driver(be, self.order, self.ablation, frame_cache, self.pass2_layout, scope)
        self.encode, self.hint = be.encode_one, be.hint
        self.notes = artifact_notes(self.manifest)

    @property
    def reasoner(self):
        return self.backend.reasoner

    def describe(self) -> dict:
        """What this engine resolved to (edgevr.engine's describe contract): the artifact is the model."""
        r = self.backend.reasoner
        params = dict(backbone=self.manifest["backbone"].get("params"),
                      reasoner=sum(int(v.size) for v in r.values()) if r is not None else 0)
        return dict(backend="onnx", model=str(self.backend.root), reasoner="artifact" if r is not None else None,
                    order=self.order, ablation=self.ablation, pass2_layout=self.pass2_layout,
                    decode=self.backend.decode_kind(), params=params,
                    notes=[text for text, _ in self.notes] + ([f"the native decode step is off: "
                                                                f"{self.backend.native_failed}"]
                                                               if self.backend.native_failed else []))


def artifact_notes(manifest: dict, cpu: dict | None = None) -> list[tuple[str, bool]]:
    """What to tell the user about running this artifact on this CPU (a dynamic-int8 weight type that is slow or
    saturates here): (one line, whether it changes answers) each."""
    from edgevr.hw import int8_artifact_note

    q = manifest.get("quantization") or {}
    dynamic = "int8" in (q.get("llm"), q.get("vision")) and q.get("int8_method") == "dynamic"
    note = int8_artifact_note(q.get("int8_weight_type"), cpu) if dynamic else None
    return [note] if note else []


def _check_finite(table: np.ndarray, path: Path, rows: int = 4096) -> None:
    """The token-embedding table holds only finite numbers (read in blocks: it can be GBs, memory-mapped)."""
    for i in range(0, table.shape[0], rows):
        if not np.isfinite(table[i:i + rows]).all():
            raise EdgevrError(f"{path.name} holds non-finite embeddings (NaN or inf) from row {i}; re-export it")


def _have_cuda_kernel() -> bool:
    from edgevr import kernels_np

    return kernels_np.HAVE_CUDA
