"""The torch-free deploy runtime: numpy, onnxruntime, tokenizers, pillow, jinja2 and edgevr's own kernels.
Nothing here imports torch or transformers."""

from edgevr.deploy.artifact import MANIFEST_VERSION, load_manifest
from edgevr.deploy.engine import DeployEngine

__all__ = ["DeployEngine", "MANIFEST_VERSION", "load_manifest"]
