"""Checkpoints, the trained reasoner directory and the plain+adapter control's merged model, safetensors + JSON
only (no pickle), written atomically.

OUT/checkpoints/step-N/: trainable.safetensors, optimizer.safetensors + optimizer.json, rng-rankR.safetensors +
rng-rankR.json (torch, CUDA, numpy and python RNG of every rank), state.json (step, scheduler, config, the run's
identity) and, written last, files.sha256 (the sha256 of every other file, `sha256sum` format). Every rank writes
into .tmp-step-N, rank 0 fsyncs and renames it; the last `keep` are kept. Loading one restores the run exactly
(the data order is a function of seed and step). --resume takes the newest checkpoint whose files match
files.sha256 (a note on stderr for each newer one that does not) and refuses one written for another model or
other settings (run_identity: everything but the RESUMABLE fields).
"""

from __future__ import annotations

import json
import random
import re
import shutil
import warnings
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from edgevr.errors import EdgevrError
from edgevr.files import atomic_dir, replace_dir, sha256_file, write_json
from edgevr.train.config import TrainConfig
from edgevr.train.distributed import Dist
from edgevr.train.model import Trainable


def _save_tensors(path: Path, tensors: dict) -> None:
    from safetensors.torch import save_file

    save_file({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, str(path))


def _load_tensors(path: Path) -> dict:
    from safetensors.torch import load_file

    return load_file(str(path))


def optimizer_to_files(opt) -> tuple[dict, dict]:
    sd = opt.state_dict()
    tensors, meta = {}, {"param_groups": sd["param_groups"], "scalars": {}}
    for i, st in sd["state"].items():
        for k, v in st.items():
            if torch.is_tensor(v):
                tensors[f"{i}.{k}"] = v
            else:
                meta["scalars"][f"{i}.{k}"] = v
    return tensors, meta


def optimizer_from_files(tensors: dict, meta: dict) -> dict:
    state: dict[int, dict] = {}
    for key, v in list(tensors.items()) + list(meta["scalars"].items()):
        i, k = key.split(".", 1)
        state.setdefault(int(i), {})[k] = v
    return {"state": state, "param_groups": meta["param_groups"]}


def rng_state() -> tuple[dict, dict]:
    np_state = np.random.get_state()
    tensors = {"torch": torch.get_rng_state(), "numpy": torch.from_numpy(np_state[1].astype(np.int64))}
    if torch.cuda.is_available():
        tensors.update({f"cuda{i}": s for i, s in enumerate(torch.cuda.get_rng_state_all())})
    py = random.getstate()
    meta = {"python": [py[0], list(py[1]), py[2]], "numpy": [np_state[0], int(np_state[2]), int(np_state[3]),
                                                             float(np_state[4])]}
    return tensors, meta


def set_rng_state(tensors: dict, meta: dict) -> None:
    torch.set_rng_state(tensors["torch"])
    cuda = [tensors[f"cuda{i}"] for i in range(torch.cuda.device_count()) if f"cuda{i}" in tensors]
    if cuda and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(cuda)
    v, keys, g = meta["python"]
    random.setstate((v, tuple(keys), g))
    name, pos, has_gauss, cached = meta["numpy"]
    np.random.set_state((name, tensors["numpy"].numpy().astype(np.uint32), pos, has_gauss, cached))


def _json_safe(obj):
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, (int, float, str, bool)) or obj is None:
        return obj
    if torch.is_tensor(obj):
        return obj.tolist()
    return None


SUMS = "files.sha256"
# TrainConfig fields a --resume may change; every other one (and the model's identity) must match the checkpoint.
# batch_size and grad_accum may change as long as the global batch (with the world size) stays the same.
RESUMABLE = {"out", "resume", "save_every", "keep", "log_every", "hint_warn", "progress", "val_data", "val_batches",
             "mcq_eval", "skip_bad", "max_bad_steps", "batch_size", "grad_accum", "model"}


def checkpoints(out: str) -> list[Path]:
    """The checkpoint directories of a run (step-N, intact or not), oldest first."""
    root = Path(out) / "checkpoints"
    if not root.is_dir():
        return []
    found = [p for p in root.iterdir() if p.is_dir() and re.fullmatch(r"step-\d+", p.name)]
    return sorted(found, key=lambda p: int(p.name.split("-")[1]))


def write_sums(d: Path) -> None:
    """files.sha256 over every other file of the checkpoint directory d; written last."""
    names = sorted(p.name for p in d.iterdir() if p.is_file() and p.name != SUMS)
    (d / SUMS).write_text("".join(f"{sha256_file(d / n)}  {n}\n" for n in names))


def checkpoint_problem(d: Path) -> str | None:
    """What is wrong with checkpoint directory d (None when every file matches files.sha256 and state.json
    holds a step)."""
    try:
        lines = (d / SUMS).read_text().splitlines()
    except (OSError, UnicodeDecodeError):
        return f"no readable {SUMS} (an interrupted or foreign checkpoint)"
    sums = {}
    for line in lines:
        m = re.fullmatch(r"([0-9a-f]{64})  ([\w.-]+)", line)
        if not m:
            return f"{SUMS} is malformed"
        sums[m[2]] = m[1]
    for name in ("state.json", "trainable.safetensors", "optimizer.safetensors", "optimizer.json"):
        if name not in sums:
            return f"{SUMS} does not list {name}"
    for name, digest in sums.items():
        if not (d / name).is_file():
            return f"{name} is missing"
        if sha256_file(d / name) != digest:
            return f"{name} does not match its sha256 (truncated or modified)"
    try:
        state = json.loads((d / "state.json").read_text())
        int(state["step"])
    except (ValueError, KeyError, TypeError):
        return "state.json has no step"
    return None


def pick_checkpoint(out: str, note) -> tuple[Path, dict] | None:
    """(newest intact checkpoint, its state.json) of the run, note(line) for each newer broken one; None when
    the run has no checkpoint; a one-line EdgevrError when it has some and none is intact."""
    found, broken = checkpoints(out), []
    for d in reversed(found):
        bad = checkpoint_problem(d)
        if bad is None:
            for name, why in broken:
                note(f"checkpoint {name} is corrupt ({why}); resuming from {d.name}")
            return d, json.loads((d / "state.json").read_text())
        broken.append((d.name, bad))
    if found:
        raise EdgevrError(f"--resume: no intact checkpoint in {Path(out) / 'checkpoints'} ("
                          f"{'; '.join(f'{name}: {why}' for name, why in broken)})")
    return None


def model_identity(model: str) -> dict:
    """A preset by name; a checkpoint directory by its resolved path and the sha256 of its config.json."""
    path = Path(model)
    if not path.is_dir():
        return {"preset": model}
    config = path / "config.json"
    return {"path": str(path.resolve()), "config_sha256": sha256_file(config) if config.is_file() else None}


def run_identity(cfg: TrainConfig, world: int) -> dict:
    """What a --resume must find unchanged in the checkpoint it continues."""
    return {"model": model_identity(cfg.model), "global_batch": cfg.batch_size * cfg.grad_accum * world,
            "config": {k: v for k, v in asdict(cfg).items() if k not in RESUMABLE}}


def check_resumable(state: dict, cfg: TrainConfig, world: int, where: Path) -> None:
    """EdgevrError naming every setting that differs from the run the checkpoint was written by."""
    old, new = state.get("identity"), run_identity(cfg, world)
    if not isinstance(old, dict):
        raise EdgevrError(f"--resume: {where} does not record the run it belongs to; use another --out")
    diff = []
    if old.get("model") != new["model"]:
        diff.append(f"model: {_show(old.get('model'))} -> {_show(new['model'])}")
    if old.get("global_batch") != new["global_batch"]:
        diff.append(f"global batch (batch size x grad accum x processes): {old.get('global_batch')} -> "
                    f"{new['global_batch']}")
    oc = old.get("config") or {}
    diff += [f"{k}: {oc.get(k)!r} -> {v!r}" for k, v in new["config"].items() if oc.get(k) != v]
    if diff:
        raise EdgevrError(f"--resume: {where} was written by another run ({'; '.join(diff)}); resume with the "
                          f"original settings or use another --out")


def _show(model_id) -> str:
    if not isinstance(model_id, dict):
        return repr(model_id)
    if "preset" in model_id:
        return model_id["preset"]
    return f"{model_id.get('path')} (config.json sha256 {str(model_id.get('config_sha256'))[:12]})"


def save_checkpoint(cfg: TrainConfig, d: Dist, t: Trainable, opt, sched, step: int) -> Path:
    root = Path(cfg.out) / "checkpoints"
    tmp = root / f".tmp-step-{step}"  # not "step-*": a torn one is never taken for a checkpoint
    if d.main:
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
    d.barrier()
    rt, rm = rng_state()
    _save_tensors(tmp / f"rng-rank{d.rank}.safetensors", rt)
    write_json(tmp / f"rng-rank{d.rank}.json", rm)
    d.barrier()
    final = root / f"step-{step}"
    if d.main:
        _save_tensors(tmp / "trainable.safetensors", t.named())
        ot, om = optimizer_to_files(opt)
        _save_tensors(tmp / "optimizer.safetensors", ot)
        write_json(tmp / "optimizer.json", om)
        write_json(tmp / "state.json", {"step": step, "world_size": d.world,
                                        "scheduler": _json_safe(sched.state_dict()), "config": asdict(cfg),
                                        "identity": run_identity(cfg, d.world)})
        write_sums(tmp)
        replace_dir(tmp, final, durable=True)
        for old in checkpoints(cfg.out)[:-cfg.keep] if cfg.keep > 0 else []:
            shutil.rmtree(old, ignore_errors=True)
    d.barrier()
    return final


def load_checkpoint(path: Path, cfg: TrainConfig, d: Dist, t: Trainable, opt, sched) -> int:
    """Restores weights, optimizer, scheduler and this rank's RNG from a checkpoint pick_checkpoint chose and
    check_resumable accepted; returns the step to continue from."""
    state = json.loads((path / "state.json").read_text())
    weights = _load_tensors(path / "trainable.safetensors")
    named = t.named()
    if set(weights) != set(named):
        raise EdgevrError(f"{path}: trainable tensors do not match this model")
    with torch.no_grad():
        for k, p in named.items():
            p.copy_(weights[k])
    opt.load_state_dict(optimizer_from_files(_load_tensors(path / "optimizer.safetensors"),
                                             json.loads((path / "optimizer.json").read_text())))
    sched.load_state_dict(state["scheduler"])
    rng = path / f"rng-rank{d.rank}.safetensors"
    if not rng.is_file():
        warnings.warn(f"{path}: no RNG state for rank {d.rank} (world size changed); using rank 0's")
        rng = path / "rng-rank0.safetensors"
    set_rng_state(_load_tensors(rng), json.loads(rng.with_suffix(".json").read_text()))
    return int(state["step"])


def save_reasoner_dir(t: Trainable, out_dir: Path, info: dict) -> Path:
    """reasoner.safetensors + reasoner.json (+ lora/ adapter) + train.json, replaced atomically."""
    with atomic_dir(out_dir) as tmp:
        t.reasoner.save(tmp)
        if t.lora:
            t.bb.peft_model.save_pretrained(str(tmp / "lora"))
        write_json(tmp / "train.json", info)
    return Path(out_dir)


def save_merged_dir(t: Trainable, out_dir: Path) -> Path:
    """The plain+adapter control: the backbone with its LoRA merged into the weights (on a copy), as a checkpoint
    directory --model loads."""
    import copy

    from edgevr.backbones import save_backbone

    return save_backbone(t.bb, out_dir, model=copy.deepcopy(t.bb.peft_model).merge_and_unload())
