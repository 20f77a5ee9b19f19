"""Where int8 starts to win on this CPU: one ORT MatMul at LLM layer shapes from the small preset up to 7B's MLP,
fp32 against the project's dynamic int8 export of it (edgevr.export.quantize.quantize_graph: s8 and u8 weights),
at M=1 (a decode step) and M=300 (a prefill), timed interleaved in one run.

    python benchmarks/bench_int8_widths.py [--shapes small,0.5b,1.5b,3b,7b] [--rows 1,300] [--reps 15]
                                           [--threads 2] [--tag cpu] [--out benchmarks/results]

Writes int8_widths_<tag>.json (+ .md): per shape and M, median ms and its interval per variant, x fp32 with the
per-round ratio's interval, relative L2 error against fp64, and the CPU's features (/proc/cpuinfo) with the weight
type edgevr.hw.int8_weight_type picks for it. The paper's layer: 3584 x 18944 (Qwen2.5-VL-7B's MLP up/gate).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

SHAPES = {  # (K, N): an LLM's MLP up projection at its width
    "small": (512, 1408),  # small-qwen2.5-vl
    "0.5b": (896, 4864),
    "1.5b": (1536, 8960),
    "3b": (2048, 11008),
    "7b": (3584, 18944),
}


def matmul_model(path: Path, k: int, n: int, seed: int = 0):
    import numpy as np
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    w = (np.random.default_rng(seed).standard_normal((k, n)) / np.sqrt(k)).astype(np.float32)
    g = helper.make_graph([helper.make_node("MatMul", ["x", "w"], ["y"])], "layer",
                          [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, "M", k])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, "M", n])],
                          [numpy_helper.from_array(w, "w")])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    onnx.save(m, str(path))
    return w


def sessions(tmp: Path, k: int, n: int, threads: int) -> tuple[dict, object]:
    import logging

    import onnxruntime as ort

    from edgevr.export.config import ExportConfig
    from edgevr.export.quantize import quantize_graph

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    out, w = {}, None
    for name, wtype in (("fp32", None), ("int8-s8", "s8"), ("int8-u8", "u8")):
        p = tmp / f"{name}_{k}x{n}.onnx"
        w = matmul_model(p, k, n)
        if wtype:
            logging.disable(logging.WARNING)  # quantize_dynamic's advice on the root logger, once per graph
            try:
                quantize_graph(p, 8, ExportConfig(quant="int8", int8_method="dynamic", int8_weight_type=wtype))
            finally:
                logging.disable(logging.NOTSET)
        out[name] = ort.InferenceSession(str(p), opts, providers=["CPUExecutionProvider"])
    return out, w


def main(argv=None) -> int:
    import numpy as np
    import onnxruntime as ort

    from edgevr.benchlib import measure
    from edgevr.benchlib.env import cpu_features, machine_info
    from edgevr.hw import int8_weight_type

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shapes", default=",".join(SHAPES))
    ap.add_argument("--rows", default="1,300", help="M: tokens per call (1: a decode step; 300: a prefill)")
    ap.add_argument("--reps", type=int, default=15)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--tag", default="cpu")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results"))
    args = ap.parse_args(argv)
    names = args.shapes.split(",")
    bad = [s for s in names if s not in SHAPES]
    if bad:
        ap.error(f"unknown shape(s) {', '.join(bad)}; use {','.join(SHAPES)}")
    rows = [int(x) for x in args.rows.split(",")]
    pick, why = int8_weight_type()
    report = dict(kind="int8_widths", machine=machine_info("cpu"), cpu_features=cpu_features(),
                  int8_pick=dict(weight_type=pick, why=why), onnxruntime=ort.__version__, threads=args.threads,
                  python=platform.python_version(), load_average=os.getloadavg(), results=[],
                  command="python benchmarks/bench_int8_widths.py " + " ".join(
                      argv if argv is not None else sys.argv[1:]))
    rng = np.random.default_rng(1)
    for shape in names:
        k, n = SHAPES[shape]
        with tempfile.TemporaryDirectory() as tmp:
            sess, w = sessions(Path(tmp), k, n, args.threads)
            for m in rows:
                x = rng.standard_normal((1, m, k)).astype(np.float32)
                ref = x[0].astype(np.float64) @ w.astype(np.float64)
                errs = {name: float(np.linalg.norm(s.run(None, {"x": x})[0][0] - ref) / np.linalg.norm(ref))
                        for name, s in sess.items()}
                run = measure.interleave({name: (lambda s=s: s.run(None, {"x": x})) for name, s in sess.items()},
                                         warmup=2, reps=args.reps)
                ratios = measure.ratios(run["reps"], [(v, "fp32") for v in sess if v != "fp32"])
                row = dict(shape=shape, K=k, N=n, M=m, variants={})
                for name in sess:
                    s = measure.mode_summary(run["reps"][name], 1)
                    r = ratios.get(f"{name}/fp32")
                    row["variants"][name] = dict(ms_p50=s["latency_ms_p50"], ms_ci=s["latency_ms_ci"],
                                                 rel_err_vs_fp64=errs[name],
                                                 **({"x_fp32": r["median"], "x_fp32_ci": r["ci"]} if r else {}))
                report["results"].append(row)
                v = row["variants"]
                print(f"{shape:>5} {k}x{n} M={m:<4} fp32 {v['fp32']['ms_p50']:8.3f} ms | s8 "
                      f"{v['int8-s8']['x_fp32']:.2f}x (err {v['int8-s8']['rel_err_vs_fp64']:.1e}) | u8 "
                      f"{v['int8-u8']['x_fp32']:.2f}x (err {v['int8-u8']['rel_err_vs_fp64']:.1e})", flush=True)
    report["load_average_after"] = os.getloadavg()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"int8_widths_{args.tag}.json").write_text(json.dumps(report, indent=2))
    (out / f"int8_widths_{args.tag}.md").write_text(markdown(report))
    print(f"wrote {out / f'int8_widths_{args.tag}.json'}")
    return 0


def markdown(report: dict) -> str:
    m = report["machine"]
    lines = [f"# int8 vs fp32 by layer width ({m.get('processor')}, {report['threads']} threads)", "",
             f"CPU features: {' '.join(report['cpu_features'])}; edgevr's pick: {report['int8_pick']['why']}.",
             f"Command: `{report['command']}`", "",
             "| shape | K x N | M | fp32 ms | s8 x fp32 [95% CI] | s8 rel err | u8 x fp32 [95% CI] | u8 rel err |",
             "|---|---|---|---|---|---|---|---|"]
    for r in report["results"]:
        v = r["variants"]
        s8, u8 = v["int8-s8"], v["int8-u8"]
        lines.append(f"| {r['shape']} | {r['K']}x{r['N']} | {r['M']} | {v['fp32']['ms_p50']:.3f} | "
                     f"{s8['x_fp32']:.2f} [{s8['x_fp32_ci'][0]:.2f}, {s8['x_fp32_ci'][1]:.2f}] | "
                     f"{s8['rel_err_vs_fp64']:.1e} | {u8['x_fp32']:.2f} [{u8['x_fp32_ci'][0]:.2f}, "
                     f"{u8['x_fp32_ci'][1]:.2f}] | {u8['rel_err_vs_fp64']:.1e} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
