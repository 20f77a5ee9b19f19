"""bitsandbytes weights for the torch path (`--quant bnb-int8 | bnb-nf4`), on CPU or GPU: the language model's
linear layers become Linear8bitLt / Linear4bit (nf4); embeddings, lm_head and the vision encoder stay as they
are."""

from __future__ import annotations

import torch
from torch import nn

from edgevr.constants import TORCH_QUANTS
from edgevr.errors import EdgevrError

BNB_QUANTS = tuple(q for q in TORCH_QUANTS if q != "none")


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


def quantize_bnb(model: nn.Module, quant: str) -> nn.Module:
    """Replace the language model's nn.Linear layers, in place."""
    if quant not in BNB_QUANTS:
        raise EdgevrError(f"unknown --quant {quant!r} for the torch backend; use none, {', '.join(BNB_QUANTS)}")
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
