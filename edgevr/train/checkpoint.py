"""Checkpoints and the trained reasoner directory, safetensors + JSON only (no pickle), written atomically.

OUT/checkpoints/step-N/: trainable.safetensors, optimizer.safetensors + optimizer.json, rng-rankR.safetensors +
rng-rankR.json (torch, CUDA, numpy and python RNG of every rank), state.json (step, scheduler, config). Every
rank writes into .tmp-step-N, rank 0 fsyncs and renames it; the last `keep` are kept. Loading one restores the
run exactly (the data order is a function of seed and step).
"""

from __future__ import annotations

import json
import random
import shutil
import warnings
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from edgevr.errors import EdgevrError
from edgevr.files import atomic_dir, replace_dir, write_json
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


def checkpoints(out: str) -> list[Path]:
    """The complete checkpoints of a run directory, oldest first."""
    root = Path(out) / "checkpoints"
    if not root.is_dir():
        return []
    found = [p for p in root.iterdir() if p.is_dir() and p.name.startswith("step-") and (p / "state.json").is_file()]
    return sorted(found, key=lambda p: int(p.name.split("-")[1]))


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
                                        "scheduler": _json_safe(sched.state_dict()), "config": asdict(cfg)})
        replace_dir(tmp, final, durable=True)
        for old in checkpoints(cfg.out)[:-cfg.keep] if cfg.keep > 0 else []:
            shutil.rmtree(old, ignore_errors=True)
    d.barrier()
    return final


def load_checkpoint(path: Path, cfg: TrainConfig, d: Dist, t: Trainable, opt, sched) -> int:
    """Restores weights, optimizer, scheduler and this rank's RNG; returns the step to continue from."""
    state = json.loads((path / "state.json").read_text())
    old = state["config"]
    old_gbs = old["batch_size"] * old["grad_accum"] * state["world_size"]
    if old_gbs != cfg.batch_size * cfg.grad_accum * d.world or old["stage"] != cfg.stage:
        raise EdgevrError(f"{path}: the checkpoint was written with stage {old['stage']} and global batch "
                          f"{old_gbs}; this run has stage {cfg.stage} and global batch "
                          f"{cfg.batch_size * cfg.grad_accum * d.world}")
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
