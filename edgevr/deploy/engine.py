"""The torch-free loop on onnxruntime: encode once, pass-1 prefill with a KV cache, the fused reasoner kernel,
re-encode with the hint, a suffix-only pass-2 prefill on top of pass 1's cache, greedy decoding. The same
algorithm as edgevr.runtime.Engine._fast for one sample."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort

from edgevr.deploy.artifact import load_manifest
from edgevr.deploy.preprocess import build_processor, mrope_positions
from edgevr.deploy.text import Text
from edgevr.errors import EdgevrError
from edgevr.result import Result, Stopwatch
from edgevr.sequence import REENCODED

MODES = ("baseline", "loop", "adaptive")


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
        opts = ort.SessionOptions()
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        # masked softmax scores underflow to denormals, which this class of CPU handles ~6x slower; flushing
        # them changes attention weights of ~1e-45 only (the export gate's logits/tokens are unaffected)
        opts.add_session_config_entry("session.set_denormal_as_zero", "1")
        if threads:
            opts.intra_op_num_threads = threads
        try:
            self.sess = ort.InferenceSession(str(path), opts, providers=providers)
        except Exception as e:  # onnxruntime raises its own exception types for invalid graphs
            raise EdgevrError(f"{path.name} could not be loaded by onnxruntime: {str(e).splitlines()[0]}") from None
        self.inputs = {i.name: i for i in self.sess.get_inputs()}
        self.outputs = [o.name for o in self.sess.get_outputs()]
        self.cuda = self.sess.get_providers()[0] == "CUDAExecutionProvider"

    def run(self, feeds: dict, device_outputs: tuple = ()) -> dict:
        feeds = {k: v for k, v in feeds.items() if k in self.inputs}  # the exporter drops unused inputs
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


def causal_mask(start: int, q_len: int, total: int) -> np.ndarray:
    q = np.arange(start, start + q_len)[:, None]
    return (np.arange(total)[None, :] <= q)[None, None]


def gemma_masks(ids: np.ndarray, q_len: int, image_token_id: int, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Gemma3Backbone.masks for one unpadded sequence: causal OR same image block, and the sliding window."""
    L = len(ids)
    is_img = ids == image_token_id
    start = is_img & ~np.concatenate([[False], is_img[:-1]])
    block = np.where(is_img, np.cumsum(start), 0)
    q, k = np.arange(L - q_len, L), np.arange(L)
    full = (k[None, :] <= q[:, None]) | ((block[q][:, None] == block[None, :]) & (block[q][:, None] > 0))
    sliding = full & (q[:, None] - k[None, :] < window)
    return full[None, None], sliding[None, None]


def softmax_max(logits: np.ndarray) -> float:
    x = logits.astype(np.float64)
    e = np.exp(x - x.max())
    return float(e.max() / e.sum())


class DeployEngine:
    def __init__(self, artifact: str | Path, device: str = "auto", threads: int = 0, keep_logits: bool = False,
                 check_hashes: bool = True, backbone: str | None = None, kernel_threads: int = 0):
        self.root, self.kernel_threads = Path(artifact), kernel_threads
        self.manifest = m = load_manifest(artifact, backbone=backbone, check_hashes=check_hashes)
        files, self.bb = m["files"], m["backbone"]
        self.kind, self.keep_logits = self.bb["kind"], keep_logits
        self.order, self.ablation = m.get("order", "image_first"), m.get("ablation")
        self.providers = providers_for(device)
        self.vision = Graph(self.root / files["vision"], self.providers, threads)
        self.decoder = Graph(self.root / files["decoder"], self.providers, threads)
        self.embed_table = np.load(self.root / files["embed"], mmap_mode="r")
        self.reasoner = None
        if "reasoner" in files:  # absent for the duplicate_image ablation
            with np.load(self.root / files["reasoner"]) as f:
                self.reasoner = {k: np.ascontiguousarray(f[k], dtype=np.float32) for k in f.files}
        self.no_mlp = bool(m.get("reasoner", {}).get("no_mlp", False))
        self.text = Text((self.root / files["tokenizer"]).read_text(), (self.root / files["chat_template"]).read_text(),
                         m["sequence"])
        self.proc = build_processor(m["preprocess"])
        self.n_layers = int(self.bb["n_layers"])
        self.eos = set(self.bb["eos_ids"])
        self.image_token = int(self.bb["image_token_id"])
        self._check_dims()

    def _check_dims(self) -> None:
        d, v = self.bb["llm_width"], self.bb["vision_width"]
        got = dict(decoder=self.decoder.inputs["inputs_embeds"].shape[-1], embed=self.embed_table.shape[1],
                   vision=self.vision.inputs["hint"].shape[-1])
        want = dict(decoder=d, embed=d, vision=v)
        if self.reasoner is not None:
            got["reasoner"], want["reasoner"] = self.reasoner["wu"].shape[0], self.bb["slots"] * v
        bad = [f"{k} {got[k]} != {want[k]}" for k in want if isinstance(got[k], int) and got[k] != want[k]]
        if bad:
            raise EdgevrError(f"artifact {self.root}: files do not match the manifest's backbone dims "
                              f"({'; '.join(bad)})")

    # --- stages ------------------------------------------------------------------------------------------------
    def encode(self, px, hint: np.ndarray | None = None) -> np.ndarray:
        """Image embeddings (n_tokens, d), with `hint` (n_patches, vision_width) added at the patch embeddings."""
        if hint is None:
            hint = np.zeros((px.n_patches, self.bb["vision_width"]), dtype=np.float32)
        return self.vision.run({**px.feeds, "hint": hint})["image_embeds"]

    def hint(self, z: np.ndarray, px) -> np.ndarray:
        from edgevr.kernels_np import reasoner_fused_np

        if self.reasoner is None:
            raise EdgevrError(f"artifact {self.root} has no reasoner (exported for the duplicate_image ablation)")
        pt, ps = self.proc.patch_map(px)
        zeros = np.zeros((px.n_patches, self.bb["vision_width"]), dtype=np.float32)
        device = "cuda" if self.decoder.cuda and _have_cuda_kernel() else "cpu"
        z = np.ascontiguousarray(z, dtype=np.float32)
        if device == "cuda":
            return reasoner_fused_np(z, self.reasoner, pt, ps, zeros, no_mlp=self.no_mlp, device=device)
        w = self.reasoner
        work = z.shape[0] * w["wu"].size + (0 if self.no_mlp else z.shape[0] * (w["w1"].size * 2 + w["w2"].size))
        threads = self.kernel_threads or (1 if work < 1 << 24 else 0)  # OpenMP start-up costs more than tiny work
        return reasoner_fused_np(z, w, pt, ps, zeros, no_mlp=self.no_mlp, num_threads=threads)

    def embed(self, ids: list[int], image_embeds: np.ndarray | None) -> np.ndarray:
        ids = np.asarray(ids, dtype=np.int64)
        x = np.asarray(self.embed_table[np.minimum(ids, self.embed_table.shape[0] - 1)], dtype=np.float32)
        if image_embeds is not None:
            at = np.flatnonzero(ids == self.image_token)
            x[at] = image_embeds[:len(at)]
        return x[None]

    def positions(self, ids: list[int], grids: list) -> np.ndarray:
        if self.bb.get("mrope"):
            return mrope_positions(np.asarray(ids), self.image_token, grids, self.bb["merge_size"])[:, None]
        return np.arange(len(ids), dtype=np.int64)[None]

    def empty_cache(self) -> dict:
        shape = (1, self.bb["n_kv_heads"], 0, self.bb["head_dim"])
        return {f"past_{kv}_{i}": np.zeros(shape, dtype=np.float32)
                for i in range(self.n_layers) for kv in ("key", "value")}

    def step(self, all_ids: np.ndarray, x: np.ndarray, pos: np.ndarray, cache: dict):
        """Run the last x.shape[1] tokens of all_ids on top of cache: (last logits, hidden states, new cache)."""
        q_len, total = x.shape[1], len(all_ids)
        if self.kind == "gemma3":
            full, sliding = gemma_masks(all_ids, q_len, self.image_token, self.bb["sliding_window"])
        else:
            full = sliding = causal_mask(total - q_len, q_len, total)
        names = [f"present_{kv}_{i}" for i in range(self.n_layers) for kv in ("key", "value")]
        out = self.decoder.run({"inputs_embeds": x, "position_ids": pos, "attention_mask": full,
                                "sliding_mask": sliding, **cache}, device_outputs=tuple(names))
        new = {n.replace("present_", "past_"): out[n] for n in names}
        return out["logits"][0].astype(np.float32), out["hidden_states"][0], new

    def image_states(self, hidden: np.ndarray, ids: list[int]) -> np.ndarray:
        """Final-layer states at the first image span's tokens (edgevr.loop.image_states)."""
        ids = np.asarray(ids)
        is_img = ids == self.image_token
        block = np.cumsum(is_img & ~np.concatenate([[False], is_img[:-1]]))
        return hidden[is_img & (block == 1)]

    # --- the loop ----------------------------------------------------------------------------------------------
    def answer(self, image, prompt: str, mode: str = "loop", tau: float = 0.9, max_new_tokens: int = 32,
               force_tokens: list[int] | None = None) -> Result:
        """force_tokens (validation): decode by feeding these tokens instead of the argmax (teacher forcing);
        `tokens` is still each step's argmax, so it can be compared step by step against a reference."""
        if mode not in MODES:
            raise EdgevrError(f"unknown mode {mode!r} for the onnx backend; use one of {', '.join(MODES)}")
        sw = Stopwatch()
        abl = None if self.ablation == "no_mlp" else self.ablation
        with sw("preprocess"):
            px = self.proc(image)
            plan = self.text.plan(prompt, px.n_tokens, self.order, abl, baseline=mode == "baseline")
        with sw("layout"):
            ids1, L1 = plan.pass1_ids, len(plan.pass1_ids)
            if plan.pass2_ids is None or not plan.prefix_reuse:
                ids, pos = ids1, self.positions(ids1, [px.grid])
            else:
                ids, pos = plan.pass2_ids, self.positions(plan.pass2_ids, [px.grid, px.grid])
            ids = np.asarray(ids, dtype=np.int64)
        with sw("vision"):
            h_v = self.encode(px)
        with sw("pass1"):
            logits, hidden1, cache = self.step(ids[:L1], self.embed(ids1, h_v), pos[..., :L1], self.empty_cache())
        prob = softmax_max(logits)
        run_pass2 = mode in ("loop", "adaptive") and plan.pass2_ids is not None
        if mode == "adaptive" and prob > tau:
            run_pass2 = False
        final_ids, final_pos = ids[:L1], pos[..., :L1]
        if run_pass2:
            with sw("reasoner+reencode"):
                if plan.pass2_images[-1] == REENCODED:
                    second = self.encode(px, self.hint(self.image_states(hidden1, ids1), px))
                else:
                    second = h_v
            with sw("pass2"):
                if plan.prefix_reuse:
                    logits, _, cache = self.step(ids, self.embed(ids[L1:], second), pos[..., L1:], cache)
                else:  # no_original: the re-encoded image replaces the original, nothing to reuse
                    logits, _, cache = self.step(ids, self.embed(ids, second), pos, self.empty_cache())
            final_ids, final_pos = ids, pos
        with sw("decode"):
            tokens, kept = self._greedy(logits, cache, final_ids, final_pos, max_new_tokens, force_tokens)
        return Result(tokens, self.text.decode(tokens), mode, dict(sw.ms), skipped_pass2=not run_pass2,
                            first_token_prob=prob, logits=kept if self.keep_logits else None)

    def _greedy(self, logits, cache, ids, pos, max_new_tokens, forced=None):
        last = int(pos[..., -1].max())
        n = max_new_tokens if forced is None else len(forced)
        out, kept = [], []
        for step in range(n):
            if self.keep_logits:
                kept.append(logits)
            nxt = int(np.argmax(logits))
            out.append(nxt)
            if forced is not None:
                nxt = forced[step]
            if step == n - 1 or (forced is None and nxt in self.eos):
                break
            ids = np.append(ids, -1)
            p = np.full(pos.shape[:-1] + (1,), last + 1 + step, dtype=np.int64)
            logits, _, cache = self.step(ids, self.embed([nxt], None), p, cache)
        return out, kept


def _have_cuda_kernel() -> bool:
    from edgevr import kernels_np

    return kernels_np.HAVE_CUDA


def run_artifact(artifact, image, prompt: str, mode: str = "loop", tau: float = 0.9, max_new_tokens: int = 32,
                 device: str = "auto") -> Result:
    if artifact is None:
        raise EdgevrError("--backend onnx needs --artifact DIR (make one with `edgevr export`)")
    return DeployEngine(artifact, device=device).answer(image, prompt, mode=mode, tau=tau,
                                                        max_new_tokens=max_new_tokens)
