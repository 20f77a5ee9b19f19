"""`python -m edgevr.dora [flags]`: the edgevr dora-rs node (see edgevr.dora_node)."""

import sys

from edgevr.dora_node import main

if __name__ == "__main__":
    sys.exit(main())
