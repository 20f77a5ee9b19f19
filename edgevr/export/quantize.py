"""Weight quantisation of the exported graphs (MatMulNBits int4/int8, or quantize_dynamic int8) and the byte
accounting of what it saved."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from edgevr.errors import EdgevrError
from edgevr.export.config import ExportConfig

INT8_WEIGHT_TYPES = ("s8", "u8")


def quantize_graph(path: Path, bits: int, cfg: ExportConfig) -> None:
    """Weight quantisation of every MatMul with a constant weight, in place."""
    import logging

    import onnx

    for name in ("onnxruntime.quantization", "onnxruntime.quantization.matmul_nbits_quantizer"):
        logging.getLogger(name).setLevel(logging.WARNING)

    large = path.with_name(path.name + ".data").exists()
    if bits == 8 and cfg.int8_method == "dynamic":
        from onnxruntime.quantization import QuantType, quantize_dynamic

        tmp = path.with_name(path.stem + ".q.onnx")
        if cfg.int8_weight_type not in INT8_WEIGHT_TYPES:
            raise EdgevrError(f"unknown int8 weight type {cfg.int8_weight_type!r}; use "
                              f"{' or '.join(INT8_WEIGHT_TYPES)}")
        wtype = QuantType.QUInt8 if cfg.int8_weight_type == "u8" else QuantType.QInt8
        logging.disable(logging.INFO)  # quantize_dynamic logs every tensor on the root logger
        try:
            quantize_dynamic(str(path), str(tmp), weight_type=wtype, op_types_to_quantize=["MatMul"],
                             per_channel=True, reduce_range=cfg.int8_reduce_range, use_external_data_format=large)
        finally:
            logging.disable(logging.NOTSET)
        tmp.replace(path)
        return
    from onnxruntime.quantization.matmul_nbits_quantizer import (DefaultWeightOnlyQuantConfig,
                                                                 HQQWeightOnlyQuantConfig, MatMulNBitsQuantizer)

    block = cfg.int4_block
    level = cfg.int8_accuracy_level() if bits == 8 else cfg.accuracy_level
    if cfg.hqq and bits == 4:
        algo = HQQWeightOnlyQuantConfig(block_size=block, bits=bits)
    else:
        algo = DefaultWeightOnlyQuantConfig(block_size=block, is_symmetric=cfg.int4_sym, bits=bits,
                                            accuracy_level=level)
    q = MatMulNBitsQuantizer(onnx.load(str(path)), bits=bits, block_size=block, is_symmetric=cfg.int4_sym,
                             accuracy_level=level, algo_config=algo, op_types_to_quantize=("MatMul",))
    import warnings

    with warnings.catch_warnings():  # HQQ converts read-only numpy weights to torch
        warnings.simplefilter("ignore", UserWarning)
        q.process()
    q.model.save_model_to_file(str(path), use_external_data_format=large)


def weight_bytes(path: Path) -> dict:
    """Bytes of the graph's weights: all initializers, the quantised MatMul weights (packed + scales + zero points)
    and what those weights take in fp16; MatMul/Gemm nodes whose constant weight stayed unquantised."""
    import onnx
    from onnx.helper import tensor_dtype_to_np_dtype

    model = onnx.load(str(path), load_external_data=False)  # sizes from the headers: no weights in memory
    inits = {t.name: t for t in model.graph.initializer}
    size = {k: int(np.prod(t.dims)) * tensor_dtype_to_np_dtype(t.data_type).itemsize for k, t in inits.items()}
    out = dict(total=sum(size.values()), quantized=0, quantized_fp16=0, quantized_ops=0, unquantized_matmuls=0,
               unquantized_matmul_bytes=0)
    for node in model.graph.node:
        if node.op_type == "MatMulNBits":
            attrs = {a.name: a.i for a in node.attribute}
            out["quantized"] += sum(size.get(i, 0) for i in node.input[1:4])
            out["quantized_fp16"] += attrs["K"] * attrs["N"] * 2
            out["quantized_ops"] += 1
        elif node.op_type in ("DynamicQuantizeMatMul", "MatMulInteger"):
            w = node.input[1]
            if w in inits:
                out["quantized"] += sum(size.get(i, 0) for i in node.input[1:] if i in inits)
                out["quantized_fp16"] += int(np.prod(inits[w].dims)) * 2
                out["quantized_ops"] += 1
        elif node.op_type in ("MatMul", "Gemm") and len(node.input) > 1 and node.input[1] in inits:
            out["unquantized_matmuls"] += 1
            out["unquantized_matmul_bytes"] += size[node.input[1]]
    return out


def byte_report(root: Path, fp32: dict) -> dict:
    dec = weight_bytes(root / "decoder.onnx")
    vis = weight_bytes(root / "vision.onnx")
    embed = (root / "embed_tokens.npy").stat().st_size
    embed_fp16 = np.load(root / "embed_tokens.npy", mmap_mode="r").size * 2
    llm_fp16 = fp32["total"] // 2 + embed_fp16
    return dict(decoder=dec, vision=vis, embed=embed, decoder_fp32=fp32["total"], llm_fp16=llm_fp16,
                llm=dec["total"] + embed, llm_ratio_vs_fp16=(dec["total"] + embed) / llm_fp16,
                quantized_ratio_vs_fp16=dec["quantized"] / dec["quantized_fp16"] if dec["quantized_fp16"] else None,
                files={p.name: p.stat().st_size for p in sorted(root.iterdir()) if p.is_file()})
