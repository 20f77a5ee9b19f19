"""Quantised weights for the torch path, the language model's linear layers only (embeddings, lm_head and the
vision encoder stay as they are): bitsandbytes (`--quant bnb-int8 | bnb-nf4`, CPU or GPU: Linear8bitLt /
Linear4bit nf4), or torch's own dynamic int8 (`--quant torch-int8`, CPU, fp32 models: DynamicQuantizedLinear,
int8 weights per output channel and int8 activations quantised per call, fbgemm/x86 kernels). Compared on an AVX2
CPU without VNNI by `python benchmarks/bench_int8.py --torch` (benchmarks/results/int8_torch_cpu_1thread.json)."""

from __future__ import annotations

import torch
from torch import nn

from edgevr.constants import TORCH_QUANTS
from edgevr.errors import EdgevrError

BNB_QUANTS = tuple(q for q in TORCH_QUANTS if q.startswith("bnb-"))


def _bnb():
    try:
        import bitsandbytes
    except ImportError:
        raise EdgevrError("--quant bnb-* needs bitsandbytes: pip install 'edgevr[quant]' "
                          "(or pip install bitsandbytes==0.50.2)") from None
    return bitsandbytes


def quantized_linear(lin: nn.Linear, quant: str) -> nn.Module:
    bnb = _bnb()
    w = lin.weight.data.detach().float().clone()
    if quant == "bnb-int8":
        new = bnb.nn.Linear8bitLt(lin.in_features, lin.out_features, bias=lin.bias is not None,
                                  has_fp16_weights=False, threshold=6.0)
        new.weight = bnb.nn.Int8Params(w, requires_grad=False, has_fp16_weights=False)
    else:
        new = bnb.nn.Linear4bit(lin.in_features, lin.out_features, bias=lin.bias is not None,
                                compute_dtype=lin.weight.dtype, quant_type="nf4")
        new.weight = bnb.nn.Params4bit(w.to(lin.weight.dtype), requires_grad=False, quant_type="nf4")
    if lin.bias is not None:
        new.bias = nn.Parameter(lin.bias.data.detach().clone(), requires_grad=False)
    return new.to(lin.weight.device)  # moving the params to a device is what quantises them


def quantize_model(model: nn.Module, quant: str) -> nn.Module:
    """Replace the language model's nn.Linear layers, in place."""
    if quant not in TORCH_QUANTS or quant == "none":
        raise EdgevrError(f"unknown --quant {quant!r} for the torch backend; use {', '.join(TORCH_QUANTS)}")
    if quant == "torch-int8":
        return quantize_torch_int8(model)
    n = 0
    with torch.no_grad():
        for mod in list(model.model.language_model.modules()):
            for child_name, child in list(mod.named_children()):
                if type(child) is nn.Linear:
                    setattr(mod, child_name, quantized_linear(child, quant))
                    n += 1
    if n == 0:
        raise EdgevrError("no linear layers to quantise in the language model")
    model.edgevr_quant = dict(method=quant, layers=n)
    return model


def quantize_torch_int8(model: nn.Module) -> nn.Module:
    import warnings

    lm = model.model.language_model
    if any(p.device.type != "cpu" for p in lm.parameters()):
        raise EdgevrError("--quant torch-int8 runs on CPU only (fbgemm kernels); use bnb-int8 on a GPU")
    if any(p.dtype != torch.float32 for p in lm.parameters()):
        raise EdgevrError("--quant torch-int8 quantises fp32 weights: use it with --dtype fp32")
    n = sum(type(m) is nn.Linear for m in lm.modules())
    if n == 0:
        raise EdgevrError("no linear layers to quantise in the language model")
    with warnings.catch_warnings():  # torch.ao.quantization warns that it is deprecated; it is what torch ships
        warnings.simplefilter("ignore")
        from torch.ao.quantization import per_channel_dynamic_qconfig, quantize_dynamic

        quantize_dynamic(lm, {nn.Linear: per_channel_dynamic_qconfig}, dtype=torch.qint8, inplace=True)
    model.edgevr_quant = dict(method="torch-int8", layers=n)
    return model
