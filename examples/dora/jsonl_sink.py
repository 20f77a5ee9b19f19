"""dora sink node: appends every answer (the `text` input and its metadata) as one JSON line.

env: OUT (default: answers.jsonl in the working directory)."""

import json
import os

from dora import Node

out = os.environ.get("OUT", "answers.jsonl")
node = Node()
with open(out, "a", encoding="utf-8") as f:
    for event in node:
        if event["type"] == "INPUT" and "text" in event["id"]:
            row = {"answer": event["value"].to_pylist()[0], **(event.get("metadata") or {})}
            f.write(json.dumps(row, default=str) + "\n")
            f.flush()
