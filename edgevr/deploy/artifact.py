"""The artifact directory: manifest.json + the files it lists, each with its sha256."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from edgevr.errors import EdgevrError

FORMAT = "edgevr-artifact"
MANIFEST_VERSION = 1
KINDS = ("qwen2_5_vl", "gemma3", "llava_ov_1_5")
REQUIRED_FILES = ("vision", "decoder", "embed", "tokenizer", "chat_template")


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def hash_files(root: Path) -> dict[str, str]:
    """sha256 of every file under root except the manifest, by relative path."""
    return {str(p.relative_to(root)): sha256(p) for p in sorted(root.rglob("*"))
            if p.is_file() and p.name != "manifest.json"}


def load_manifest(artifact: str | Path, backbone: str | None = None, check_hashes: bool = True) -> dict:
    """Read and check ART/manifest.json: format, version, backbone, and that every file is there, untouched,
    and nothing unlisted was added."""
    root = Path(artifact) if artifact is not None else None
    if root is None or not root.is_dir():
        raise EdgevrError(f"artifact {artifact!r} is not a directory (make one with `edgevr export`)")
    mf = root / "manifest.json"
    if not mf.is_file():
        raise EdgevrError(f"artifact {root}: no manifest.json (an incomplete or failed export?)")
    try:
        m = json.loads(mf.read_text())
    except json.JSONDecodeError as e:
        raise EdgevrError(f"artifact {root}: manifest.json is not valid JSON ({e})") from None
    if not isinstance(m, dict) or m.get("format") != FORMAT:
        raise EdgevrError(f"artifact {root}: manifest.json is not an edgevr artifact manifest")
    version = m.get("version")
    if not isinstance(version, int) or version > MANIFEST_VERSION or version < 1:
        raise EdgevrError(f"artifact {root}: manifest version {version!r} is not supported by this edgevr "
                          f"(it reads version {MANIFEST_VERSION}); re-export it or upgrade edgevr")
    kind = m.get("backbone", {}).get("kind")
    if kind not in KINDS:
        raise EdgevrError(f"artifact {root}: unknown backbone {kind!r} (supported: {', '.join(KINDS)})")
    if backbone is not None and backbone not in (kind, m["backbone"].get("name")):
        raise EdgevrError(f"artifact {root} holds backbone {kind!r} ({m['backbone'].get('name')}), "
                          f"not {backbone!r}")
    files = m.get("files", {})
    missing = [k for k in REQUIRED_FILES if k not in files]
    if missing:
        raise EdgevrError(f"artifact {root}: manifest lists no {', '.join(missing)} file")
    if check_hashes:
        want = m.get("sha256", {})
        for name in set(files.values()) - set(want):
            raise EdgevrError(f"artifact {root}: {name} has no sha256 in the manifest")
        for name, digest in sorted(want.items()):
            p = root / name
            if not p.is_file():
                raise EdgevrError(f"artifact {root}: {name} is missing")
            if sha256(p) != digest:
                raise EdgevrError(f"artifact {root}: {name} does not match its sha256 in the manifest "
                                  f"(modified or corrupt); re-export the artifact")
        extra = set(hash_files(root)) - set(want)
        if extra:
            raise EdgevrError(f"artifact {root}: files not in the manifest: {', '.join(sorted(extra))}")
    return m
