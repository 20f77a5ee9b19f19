"""Writes a few synthetic frames (random noise, seeded) into examples/dora/frames/ for the example dataflow."""

from pathlib import Path

import numpy as np
from PIL import Image

out = Path(__file__).with_name("frames")
out.mkdir(exist_ok=True)
for i in range(4):
    px = np.random.RandomState(i).randint(0, 255, (90, 120, 3), dtype=np.uint8)
    Image.fromarray(px).save(out / f"frame_{i:03d}.png")
print(f"wrote 4 frames to {out}")
