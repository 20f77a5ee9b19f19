"""A run directory's records.jsonl (one object per sample, appended and flushed one by one) and config.json
(the settings, checked by --resume)."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

from edgevr.errors import EdgevrError
from edgevr.eval.config import RESUMABLE, EvalConfig


def read_records(path: Path) -> dict[str, dict]:
    """id -> record; a torn last line (an interrupted write) is dropped and the file rewritten without it."""
    if not path.is_file():
        return {}
    done, torn = {}, False
    for line in path.read_text(encoding="utf-8").splitlines():
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
            done[rec["id"]] = rec
        except (ValueError, KeyError, TypeError):
            torn = True
    if torn:
        tmp = path.with_suffix(".tmp")
        tmp.write_text("".join(json.dumps(r) + "\n" for r in done.values()), encoding="utf-8")
        tmp.replace(path)
    return done


def append_record(fh, rec: dict) -> None:
    fh.write(json.dumps(rec, ensure_ascii=False) + "\n")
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
