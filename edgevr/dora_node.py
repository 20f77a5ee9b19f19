"""A dora-rs node over one Session (`edgevr dora-node` or `python -m edgevr.dora`).

Inputs (by id, like dora's VLM nodes):
  *image*  a frame: a flat UInt8 Arrow array with metadata width, height and encoding (bgr8 | rgb8 raw pixels,
           or jpeg | png bytes); an `image_id` (or `id`) in the metadata is passed through to the answer
  *text*   a question (an Arrow array of strings; the first non-empty one is used)
Output:
  text     the answer, as a one-element string array, with metadata image_id (when the frame had one), question,
           mode, skipped_pass2, first_token_prob, cache_hit, latency_ms (frame received -> answer sent),
           dropped_frames (stale frames dropped so far) and finish_reason (stop, or length: max_new_tokens ran out)
           With --schema FILE (EDGEVR_SCHEMA) every answer is JSON valid against that JSON schema (when it stops).

Only the newest frame is kept: a frame that is replaced before it was answered is dropped and counted, never
queued. A question is answered about the newest frame (it waits for the first one). With a default question
(--question / EDGEVR_QUESTION / DEFAULT_QUESTION), every new frame is answered with it when no question is
pending. Every flag can be given in the environment (the dataflow's `env:`), e.g. EDGEVR_MODEL,
EDGEVR_REASONER, EDGEVR_BACKEND, EDGEVR_ARTIFACT, EDGEVR_MODE, EDGEVR_TAU, EDGEVR_MAX_NEW_TOKENS,
EDGEVR_CACHE_MB, EDGEVR_THREADS; flags win over the environment. Needs the `dora` extra."""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
from PIL import Image

from edgevr.cliargs import NONNEG, SEED, TOKENS, UNIT, Range, add_max_pixels
from edgevr.constants import (ABLATIONS, BACKENDS, DECODES, DEFAULT_CACHE_MB, DEFAULT_MODEL, DTYPES, MODES, ORDERS,
                              PASS2_LAYOUTS, TORCH_QUANTS)
from edgevr.errors import EdgevrError
from edgevr.latest import LatestFrame

RAW = ("bgr8", "rgb8")
ENCODED = ("jpeg", "jpg", "png")


def _env(name: str, default=None, *aliases):
    for key in (f"EDGEVR_{name}", *aliases):
        v = os.environ.get(key)
        if v not in (None, ""):
            return v
    return default


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Each flag defaults to $EDGEVR_<FLAG> (how a dataflow's `env:` configures the node); numbers from the
    environment are range-checked like the flags (argparse runs a string default through the flag's type)."""
    p.add_argument("--model", default=_env("MODEL", DEFAULT_MODEL, "MODEL_NAME_OR_PATH"))
    p.add_argument("--reasoner", default=_env("REASONER", "auto"),
                   help="a trained reasoner directory, random:SEED, init, none, or auto (the shipped model's own)")
    p.add_argument("--order", default=_env("ORDER", "image_first"), choices=ORDERS)
    p.add_argument("--pass2-layout", default=_env("PASS2_LAYOUT"), choices=PASS2_LAYOUTS,
                   help="user_turn (default) or suffix; an artifact's own for --backend onnx")
    p.add_argument("--ablation", default=_env("ABLATION"), choices=ABLATIONS)
    p.add_argument("--dtype", default=_env("DTYPE", "fp32"), choices=DTYPES)
    p.add_argument("--quant", default=_env("QUANT", "none"), choices=TORCH_QUANTS)
    p.add_argument("--seed", type=SEED, default=_env("SEED", "0"))
    p.add_argument("--backend", default=_env("BACKEND", "torch"), choices=BACKENDS)
    p.add_argument("--artifact", default=_env("ARTIFACT"))
    p.add_argument("--device", default=_env("DEVICE", "cpu"))
    p.add_argument("--decode", default=_env("DECODE", "eager"), choices=DECODES,
                   help="torch: the decode step (eager, native: the fused CPU kernel, compiled)")
    p.add_argument("--mode", default=_env("MODE", "loop"), choices=MODES)
    p.add_argument("--tau", type=UNIT, default=_env("TAU", "0.9"))
    p.add_argument("--max-new-tokens", type=TOKENS, default=_env("MAX_NEW_TOKENS", "32"))
    p.add_argument("--question", default=_env("QUESTION", None, "DEFAULT_QUESTION"),
                   help="answer every new frame with this question when none is pending")
    p.add_argument("--cache-mb", type=NONNEG, default=_env("CACHE_MB", str(DEFAULT_CACHE_MB)),
                   help=f"frame cache size in MiB (default {DEFAULT_CACHE_MB}; 0 disables)")
    p.add_argument("--threads", type=Range(int, 0, 4096), default=_env("THREADS", "0"))
    p.add_argument("--output", default=_env("OUTPUT", "text"), help="the output id answers go to")
    p.add_argument("--schema", default=_env("SCHEMA"), metavar="FILE",
                   help="a JSON schema every answer is constrained to (needs the structured extra)")
    add_max_pixels(p, default=_env("MAX_PIXELS"))


def add_parser(sub) -> None:
    p = sub.add_parser("dora-node", help="run as a dora-rs node (camera frames in, answers out)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    p.set_defaults(func=cmd_dora_node)


def decode_frame(value, metadata: dict) -> Image.Image:
    """A dora image input (flat UInt8 Arrow array + width/height/encoding metadata) as an RGB PIL image."""
    from edgevr.session import decode_image_bytes

    from edgevr.datasets import check_size

    enc = str(metadata.get("encoding", "")).lower()
    kind = str(getattr(value, "type", "uint8"))
    if kind != "uint8":  # float pixels cast to bytes would be answered as a black frame
        raise EdgevrError(f"a frame must be a flat UInt8 array, got {kind}")
    arr = np.asarray(value.to_numpy(zero_copy_only=False), dtype=np.uint8)
    if enc in RAW:
        try:
            w, h = int(metadata["width"]), int(metadata["height"])
        except (KeyError, TypeError, ValueError, OverflowError):
            raise EdgevrError(f"a {enc} frame needs integer width and height metadata") from None
        check_size(w, h, f"a {enc} frame")
        if arr.size != w * h * 3:
            raise EdgevrError(f"a {w}x{h} {enc} frame needs {w * h * 3} bytes, got {arr.size}")
        px = arr.reshape(h, w, 3)
        if enc == "bgr8":
            px = px[..., ::-1]
        return Image.fromarray(np.ascontiguousarray(px), "RGB")
    if enc in ENCODED:
        return decode_image_bytes(arr.tobytes(), f"{enc} frame")
    raise EdgevrError(f"unknown frame encoding {enc!r}: use bgr8, rgb8, jpeg or png")


def _question(value) -> str | None:
    try:
        items = value.to_pylist()
    except AttributeError:
        items = [value]
    for x in items:
        if isinstance(x, bytes):
            x = x.decode("utf-8", "replace")
        if isinstance(x, str) and x.strip():
            return x
    return None


def _plain(meta: dict) -> dict:
    return {k: v for k, v in meta.items() if isinstance(v, (str, int, float, bool))}


class FrameNode:
    """The node's state machine, independent of where events come from: feed it dora events with `handle`,
    it answers with `send(output_id, pyarrow array, metadata)`."""

    def __init__(self, session, send, mode="loop", tau=0.9, max_new_tokens=32, question=None, output="text",
                 log=lambda msg: print(msg, file=sys.stderr, flush=True), constraint=None):
        self.session, self.send, self.log, self.constraint = session, send, log, constraint
        self.mode, self.tau, self.max_new_tokens, self.question, self.output = mode, tau, max_new_tokens, question, output
        self.latest = LatestFrame()
        self.questions: list[str] = []
        self.counts = dict(answers=0, bad_frames=0, errors=0)

    @property
    def stats(self) -> dict:
        return dict(frames=self.latest.received, dropped=self.latest.dropped, **self.counts)

    def on_input(self, input_id: str, value, metadata: dict) -> None:
        if "image" in input_id:
            self.latest.put(value, metadata)
        elif "text" in input_id:
            q = _question(value)
            if q is not None:
                self.questions.append(q)

    def step(self) -> None:
        """Answer what is due: pending questions about the newest frame, else the default question."""
        if self.latest.newest is None:
            return
        if not self.questions and (not self.latest.fresh or self.question is None):
            return
        todo, self.questions = (self.questions, []) if self.questions else ([self.question], [])
        frame = self.latest.take()
        meta, t_in = frame.meta, frame.received
        try:
            image = decode_frame(frame.value, meta)
        except EdgevrError as e:
            self.counts["bad_frames"] += 1
            self.log(f"edgevr dora-node: dropped a bad frame: {e}")
            return
        for q in todo:
            try:
                ans = self.session.answer(image, q, mode=self.mode, tau=self.tau, max_new_tokens=self.max_new_tokens,
                                          constraint=self.constraint)
            except EdgevrError as e:
                self.counts["errors"] += 1
                self.log(f"edgevr dora-node: error: {e}")
                continue
            import pyarrow as pa

            out = dict(question=q, mode=ans.mode, skipped_pass2=ans.skipped_pass2,
                       first_token_prob=float(ans.first_token_prob or 0.0), cache_hit=ans.cache_hit,
                       latency_ms=round((time.perf_counter() - t_in) * 1e3, 3),
                       engine_ms=round(ans.timings_ms.get("total", 0.0), 3), dropped_frames=self.stats["dropped"],
                       finish_reason=ans.finish_reason)
            image_id = meta.get("image_id", meta.get("id"))
            if image_id is not None:
                out["image_id"] = str(image_id)
            self.counts["answers"] += 1
            self.send(self.output, pa.array([ans.answer]), out)


def run(args) -> int:
    try:
        from dora import Node
    except ImportError:
        raise EdgevrError('edgevr dora-node needs the dora extra: pip install -e ".[dora]"') from None
    from edgevr.session import Session

    from edgevr.datasets import apply_max_pixels

    apply_max_pixels(args)
    constraint = None
    if args.schema:
        from edgevr.constraint import schema_file

        constraint = schema_file(args.schema)  # a bad schema fails before the model loads
    session = Session.load(args.model, reasoner=args.reasoner, backend=args.backend, artifact=args.artifact,
                           dtype=args.dtype, order=args.order, ablation=args.ablation, quant=args.quant, seed=args.seed,
                           pass2_layout=args.pass2_layout,
                           device=args.device, cache_mb=args.cache_mb, threads=args.threads, decode=args.decode)
    try:
        node = Node()
    except Exception as e:  # dora's own error types: outside a dataflow there is no daemon to register with
        session.close()
        raise EdgevrError("edgevr dora-node runs as a node of a dora dataflow (`dora run dataflow.yml`), not on its "
                          f"own: {' '.join(str(e).split())[:200]}") from None
    fn = FrameNode(session, lambda o, v, m: node.send_output(o, v, m), args.mode, args.tau, args.max_new_tokens,
                   args.question, args.output, constraint=constraint)
    try:
        while True:
            event = node.next()
            if event is None:
                break
            try:
                queued = node.drain()
            except RuntimeError:  # dora: "Could not drain events. Channel is closed" once the inputs are done
                queued = None
            events, stop = [event, *(queued or [])], queued is None
            for ev in events:  # everything that queued while we were answering: only the newest frame survives
                if ev["type"] == "INPUT":
                    fn.on_input(ev["id"], ev["value"], ev.get("metadata") or {})
                elif ev["type"] == "STOP":
                    stop = True
            fn.step()
            if stop:
                break
        fn.step()
    finally:
        session.close(drain=False)
        s = fn.stats
        print(f"edgevr dora-node: {s['frames']} frames, {s['answers']} answers, {s['dropped']} stale frames dropped, "
              f"{s['bad_frames']} bad frames, {s['errors']} errors", file=sys.stderr, flush=True)
    return 0


def cmd_dora_node(args) -> int:
    return run(args)


def main(argv: list[str] | None = None) -> int:
    """`python -m edgevr.dora [flags]`: the same as `edgevr dora-node`, errors as one line, exit 2."""
    from edgevr.cli import main as cli_main

    return cli_main(["dora-node", *(sys.argv[1:] if argv is None else argv)])
