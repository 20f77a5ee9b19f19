"""Runs (or continues) one evaluation: items from the task, one record per item into records.jsonl, the
summary over this run's records into summary.json. The run holds OUT/.lock throughout; --resume reuses the
records whose item content (task.content_key) is still in the data, runs the rest, and drops the stale ones."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from edgevr.cliargs import check_fields
from edgevr.constants import TASK_METRICS, TASKS
from edgevr.errors import EdgevrError
from edgevr.eval import intentions, mementos, navigation
from edgevr.eval.config import EvalConfig, default_out
from edgevr.eval.engines import adopt_artifact_layout, load_engine
from edgevr.eval.records import append_record, check_resume, read_records, write_config, write_records
from edgevr.eval.task import BadSample, Context, Item, Task, item_keys
from edgevr.files import lock_dir

REGISTRY: dict[str, Task] = {t.name: t for t in (intentions.TASK, mementos.TASK, navigation.TASK)}  # = TASKS


def check_config(cfg: EvalConfig) -> None:
    check_fields(cfg)
    if cfg.task not in REGISTRY:
        raise EdgevrError(f"unknown task {cfg.task!r}; use one of {', '.join(TASKS)}")
    if cfg.limit is not None and cfg.limit < 1:
        raise EdgevrError(f"--limit must be >= 1, got {cfg.limit}")
    if cfg.max_new_tokens < 1:
        raise EdgevrError(f"--max-new-tokens must be >= 1, got {cfg.max_new_tokens}")
    if cfg.backend == "onnx" and not cfg.artifact:
        raise EdgevrError("--backend onnx needs --artifact DIR (an `edgevr export` artifact)")
    REGISTRY[cfg.task].check(cfg)


def summarize(cfg: EvalConfig, records: list[dict]) -> dict:
    good = [r for r in records if not r.get("bad")]
    return {"task": cfg.task, "n": len(good), "bad": len(records) - len(good)} | \
        REGISTRY[cfg.task].summarize(cfg, good)


def _make_out(cfg: EvalConfig) -> Path:
    out = Path(cfg.out or default_out(cfg))
    cfg.out = str(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise EdgevrError(f"cannot create {out}: {e.strerror}") from None
    return out


def run_eval(cfg: EvalConfig, resume: bool = False, engine=None, judge=None, json_path=None,
             progress: bool = True) -> dict:
    """Runs (or continues) one evaluation and returns its summary. engine/judge replace the loaded ones."""
    check_config(cfg)
    task = REGISTRY[cfg.task]
    if cfg.backend == "onnx":
        adopt_artifact_layout(cfg)
    out = _make_out(cfg)
    with lock_dir(out):
        return _run(cfg, task, out, resume, engine, judge, json_path, progress)


def _reuse(rec_path: Path, items: list[Item], keys: list[str]) -> dict[str, dict]:
    """--resume: the records of items still in the data (their ids updated to where the item sits now), written
    back in item order; one line on stderr says what was reused, what runs and what was dropped."""
    old, other = read_records(rec_path)
    done = {k: dict(old[k], id=it.id) for it, k in zip(items, keys) if k in old}
    moved = sum(done[k]["id"] != old[k].get("id") for k in done)
    stale = len(old) - len(done) + other
    write_records(rec_path, list(done.values()))
    print(f"edgevr eval: --resume: {len(done)} records reused ({moved} moved in the data), {len(items) - len(done)} "
          f"items to run, {stale} stale records dropped (changed, removed or torn)", file=sys.stderr)
    return done


def _run(cfg: EvalConfig, task: Task, out: Path, resume: bool, engine, judge, json_path, progress: bool) -> dict:
    from tqdm import tqdm

    if resume:
        check_resume(out, cfg)
    items, skipped = task.items(cfg, out)
    if cfg.limit is not None:
        items = items[:cfg.limit]
    keys = item_keys(items)
    rec_path = out / "records.jsonl"
    if resume:
        done = _reuse(rec_path, items, keys)
    else:
        done = {}
        rec_path.write_text("")
    write_config(out, cfg)
    todo = [(it, k) for it, k in zip(items, keys) if k not in done]
    if todo:
        ctx = Context(cfg, engine if engine is not None else load_engine(cfg))
        task.setup(ctx, judge)
        bar = tqdm(todo, desc=f"{cfg.task} {cfg.mode}", unit=task.unit, disable=not progress or None,
                   file=sys.stderr)
        try:
            with open(rec_path, "a", encoding="utf-8") as fh:
                for it, key in bar:
                    try:
                        rec = task.run(ctx, it)
                    except BadSample as e:
                        if not cfg.skip_bad:
                            raise EdgevrError(str(e)) from None
                        rec = {"id": it.id, "bad": str(e)}
                    rec["key"] = key
                    append_record(fh, rec)
                    done[key] = rec
        except KeyboardInterrupt:
            print(f"edgevr: {len(done)} records kept in {rec_path}; --resume continues", file=sys.stderr)
            raise
    summary = summarize(cfg, [done[k] for k in keys if k in done])
    summary["skipped"] = skipped + summary.pop("bad")
    summary.update(model=cfg.model if cfg.backend == "torch" else cfg.artifact, backend=cfg.backend,
                   reasoner=(cfg.reasoner if cfg.backend == "torch" else "artifact") if cfg.uses_reasoner else None,
                   mode=cfg.mode, tau=cfg.tau if cfg.mode == "adaptive" else None, order=cfg.order,
                   ablation=cfg.ablation, data=cfg.data, limit=cfg.limit, records=str(rec_path))
    text = json.dumps(summary, indent=2) + "\n"
    (out / "summary.json").write_text(text)
    if json_path:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(text)
    return summary


def format_summary(s: dict) -> str:
    metric = TASK_METRICS[s["task"]]
    value = s.get(metric)
    text = f"{s['task']} {s['mode']}: n={s['n']} {metric}={'n/a' if value is None else f'{value:.4f}'}"
    text += " " + REGISTRY[s["task"]].describe(s)
    return text + (f" skipped={s['skipped']}" if s["skipped"] else "")
