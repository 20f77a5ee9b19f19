"""The backbone adapters by kind (config.json's family): the one table every loader reads."""

from __future__ import annotations

from edgevr.backbones.gemma3 import Gemma3Backbone
from edgevr.backbones.llava_ov_1_5 import OneVision15Backbone
from edgevr.backbones.qwen2_5_vl import QwenBackbone

ADAPTERS = {a.kind: a for a in (QwenBackbone, Gemma3Backbone, OneVision15Backbone)}
