"""edgevr: an edge-optimised runtime for VLMs that reason back into their own vision encoder."""

from edgevr.errors import EdgevrError

__version__ = "0.1.0"
__all__ = ["EdgevrError", "__version__"]
