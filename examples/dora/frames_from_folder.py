"""dora source node: sends the images of a folder (sorted by name) as rgb8 frames, one per tick, then stops.

env: FRAMES_DIR (default: frames next to this file), LOOP (1: start again after the last frame)."""

import os
from pathlib import Path

import numpy as np
import pyarrow as pa
from dora import Node
from PIL import Image

folder = Path(os.environ.get("FRAMES_DIR", Path(__file__).with_name("frames")))
files = sorted(p for p in folder.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
if not files:
    raise SystemExit(f"frames_from_folder: no .png/.jpg images in {folder}")
loop = os.environ.get("LOOP", "0") == "1"

node = Node()
i = 0
for event in node:
    if event["type"] != "INPUT":
        continue
    if i >= len(files):
        if not loop:
            break
        i = 0
    with Image.open(files[i]) as im:
        px = np.asarray(im.convert("RGB"), dtype=np.uint8)
    h, w = px.shape[:2]
    node.send_output("image", pa.array(px.ravel()),
                     {"width": w, "height": h, "encoding": "rgb8", "image_id": files[i].name})
    i += 1
