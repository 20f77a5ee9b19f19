"""One adapter per backbone (base.py: the interface and what the backbones share; registry.py: the adapters by
kind; load.py: presets and checkpoints into adapters). Adding a backbone = one adapter module here, its line in
registry.py, its preset in edgevr.presets, and its tests."""

from __future__ import annotations

from edgevr.backbones.base import LORA_TARGETS, Backbone, ImageInput  # noqa: F401
from edgevr.backbones.load import load_backbone, save_backbone  # noqa: F401
from edgevr.backbones.registry import ADAPTERS  # noqa: F401
