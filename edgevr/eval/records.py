"""A run directory's records.jsonl (one object per sample, appended and flushed one by one, each with the "key"
of its item: a digest of the item's content, so --resume reuses a record only for the very same item wherever it
now sits in the data) and config.json (the settings, checked by --resume)."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

from edgevr.errors import EdgevrError
from edgevr.eval.config import RESUMABLE, EvalConfig


def read_records(path: Path) -> tuple[dict[str, dict], int]:
    """(key -> record, lines that are not a keyed record: a torn last line of an interrupted write, or a record
    of an older edgevr without a key)."""
    if not path.is_file():
        return {}, 0
    done, other = {}, 0
    for line in path.read_text(encoding="utf-8").splitlines():
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
            done[str(rec["key"])] = rec
        except (ValueError, KeyError, TypeError):
            other += 1
    return done, other


def _line(rec: dict) -> str:
    return json.dumps(rec, ensure_ascii=False) + "\n"


def write_records(path: Path, records: list[dict]) -> None:
    """Replaces records.jsonl with `records` (atomically)."""
    tmp = path.with_suffix(".tmp")
    tmp.write_text("".join(_line(r) for r in records), encoding="utf-8")
    tmp.replace(path)


def append_record(fh, rec: dict) -> None:
    fh.write(_line(rec))
    fh.flush()


def config_json(cfg: EvalConfig) -> dict:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items()}


def write_config(out: Path, cfg: EvalConfig) -> None:
    (out / "config.json").write_text(json.dumps(config_json(cfg), indent=2) + "\n")


def check_resume(out: Path, cfg: EvalConfig) -> None:
    path = out / "config.json"
    if not path.is_file():
        return
    old = json.loads(path.read_text())
    new = config_json(cfg)
    diff = [k for k in new if k not in RESUMABLE and old.get(k) != new[k]]
    if diff:
        shown = ", ".join(f"{k}: {old.get(k)!r} -> {new[k]!r}" for k in diff)
        raise EdgevrError(f"--resume: {out} was run with other settings ({shown}); use another --out")
