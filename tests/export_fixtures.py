"""Artifacts shared by test_export.py and test_deploy.py: each tiny preset exported once per test session."""

import atexit
import functools
import shutil
import tempfile
from pathlib import Path

from conftest import tiny_backbone

ROOT = Path(tempfile.mkdtemp(prefix="edgevr-artifacts-"))
atexit.register(shutil.rmtree, ROOT, True)


@functools.cache
def models(name: str, order: str = "image_first", ablation: str | None = None, pass2_layout: str = "user_turn"):
    """(backbone, reasoner, torch Engine) with keep_logits, the reference the artifacts are checked against."""
    from edgevr.reasoner import resolve_reasoner
    from edgevr.runtime import Engine

    bb = tiny_backbone(name)
    reasoner = resolve_reasoner("random:0", bb, order=order)
    return bb, reasoner, Engine(bb, reasoner, order=order, ablation=ablation, keep_logits=True,
                                pass2_layout=pass2_layout)


def artifact(name: str, quant: str = "none", order: str = "image_first", ablation: str | None = None,
             pass2_layout: str = "user_turn") -> Path:
    return _artifact(name, quant, order, ablation, pass2_layout)  # one cache entry however the call spells it


@functools.cache
def _artifact(name: str, quant: str, order: str, ablation: str | None, pass2_layout: str) -> Path:
    from edgevr.export import ExportConfig, export_artifact

    bb, reasoner, _ = models(name, order, ablation, pass2_layout)
    out = ROOT / f"{name}-{quant}-{order}-{ablation}-{pass2_layout}"
    export_artifact(ExportConfig(model=name, out=str(out), quant=quant, order=order, ablation=ablation,
                                 pass2_layout=pass2_layout, fixture_tokens=6), bb=bb, reasoner=reasoner,
                    progress=False)
    return out
