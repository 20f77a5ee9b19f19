"""`edgevr train | sweep | merge`: Algorithm 1 of the paper as a trainer.

Per optimizer step: a deterministic global batch of batch_size * grad_accum * world_size samples, sharded
over ranks; each micro-batch goes through edgevr.loop.two_pass_loss (the one definition of the loop) with
reduction="sum" and is divided by the answer-token count of the whole global batch, so any split of the
same global batch (micro-batches, ranks) gives the same gradient. Trainable: the reasoner (stage 1) and
the LLM's LoRA adapters (stage 2); the backbone stays frozen. Gradients of the trainable parts are
all-reduced by hand (torchrun / accelerate launch set WORLD_SIZE; gloo on CPU, nccl on GPU).

Checkpoints (OUT/checkpoints/step-N/): trainable.safetensors, optimizer.safetensors + optimizer.json,
rng-rankR.safetensors + rng-rankR.json, state.json (step, scheduler, config). Written into a temporary
folder, fsynced, renamed; the last `keep` are kept. --resume continues from the newest one exactly.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import os
import random
import shutil
import sys
import time
import warnings
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch

from edgevr.errors import EdgevrError


@dataclass
class TrainConfig:
    model: str = "tiny-qwen2.5-vl"  # preset name or local checkpoint directory
    data: str = "synthetic"  # JSONL file(s), comma-separated, or "synthetic"
    out: str = "runs/train"
    val_data: str | None = None  # JSONL for the validation loss (synthetic: OUT/data/val.jsonl)
    image_root: str | None = None  # image folder of the JSONL rows (default: the JSONL's folder)
    stage: int = 1  # 1 = reasoner only, 2 = reasoner + LoRA
    lr: float = 1e-4
    steps: int = 0  # optimizer steps; 0 = derive from epochs
    epochs: float = 1.0
    batch_size: int = 4  # micro-batch per process
    grad_accum: int = 1
    warmup: float = 0.03  # fraction of the steps (< 1) or a step count (>= 1)
    weight_decay: float = 0.0
    max_grad_norm: float = 1.0
    image_height: int = 360  # frames resized to this height, aspect kept (0 = as stored)
    max_answer_tokens: int = 256
    order: str = "image_first"
    dtype: str = "fp32"  # backbone weights; the reasoner's master weights are always fp32
    amp: str = "auto"  # auto (bf16 autocast on GPUs that support it) | bf16 | off
    reasoner_dropout: float = 0.1
    lora_rank: int = 8
    lora_alpha: int = 32
    lora_dropout: float = 0.05
    seed: int = 0  # reasoner init, data order, dropout
    model_seed: int = 0  # weights of a random preset (must match `edgevr run --seed`)
    save_every: int = 0  # checkpoint every N steps (0 = only at the end)
    keep: int = 2  # checkpoints kept
    resume: bool = False
    log_every: int = 1
    hint_warn: float = 1.0  # warn when hint norm / patch-embedding norm exceeds this
    skip_bad: bool = False
    synth_n: int = 500
    synth_size: str = "640x360"
    synth_seed: int = 0
    val_batches: int = 0  # 0 = the whole validation file
    mcq_eval: int = 0  # MCQ accuracy on this many validation rows (intentions format) at the end
    progress: bool = True


# --- distributed --------------------------------------------------------------------------------------------
@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self):
        if self.world > 1:
            torch.distributed.barrier()

    def all_reduce_(self, t: torch.Tensor, op=None) -> torch.Tensor:
        if self.world > 1:
            torch.distributed.all_reduce(t, op=op or torch.distributed.ReduceOp.SUM)
        return t


def setup_dist() -> Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    cuda = torch.cuda.is_available()
    local = int(os.environ.get("LOCAL_RANK", "0"))
    device = torch.device(f"cuda:{local}") if cuda else torch.device("cpu")
    if cuda:
        torch.cuda.set_device(device)
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if cuda else "gloo")
    rank = torch.distributed.get_rank() if world > 1 else 0
    return Dist(rank, world, local, device)


# --- data ---------------------------------------------------------------------------------------------------
def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = str(text).lower().split("x")
        return int(w), int(h)
    except ValueError:
        raise EdgevrError(f"expected WIDTHxHEIGHT, got {text!r}") from None


def resolve_data(cfg: TrainConfig, d: Dist) -> tuple[list[str], str | None]:
    """Training JSONL paths and the validation JSONL (generating the synthetic set if asked)."""
    if cfg.data != "synthetic":
        return [p for p in cfg.data.split(",") if p], cfg.val_data
    root = Path(cfg.out) / "data"
    if d.main and not (root / "train.jsonl").is_file():
        from edgevr.synth import write_dataset

        write_dataset(root, cfg.synth_n, cfg.synth_seed, size=parse_size(cfg.synth_size), progress=cfg.progress)
    d.barrier()
    return [str(root / "train.jsonl")], cfg.val_data or str(root / "val.jsonl")


def baseline_plan(plan):
    """The plain model as a Plan two_pass_loss understands: 'pass 2' is pass 1 with the original image."""
    from edgevr.sequence import ORIGINAL, Plan

    return Plan(plan.pass1_ids, list(plan.pass1_ids), [ORIGINAL], needs_reasoner=False, prefix_reuse=True)


class Examples:
    """Records -> (ImageInput, Plan, answer ids), preprocessed lazily and cached."""

    def __init__(self, bb, records, cfg: TrainConfig, device=torch.device("cpu"), cache: int = 4096):
        self.bb, self.records, self.cfg, self.device, self.cache_size = bb, records, cfg, device, cache
        eos = bb.tokenizer.eos_token_id
        self.answers = [bb.encode_text(r.answer)[:cfg.max_answer_tokens] + ([eos] if eos is not None else [])
                        for r in records]
        self._cache: dict[int, tuple] = {}

    def __len__(self) -> int:
        return len(self.records)

    def n_tokens(self, i: int) -> int:
        return len(self.answers[i])

    def get(self, i: int):
        if i not in self._cache:
            from edgevr.datasets import load_image, resize_to_height
            from edgevr.sequence import build_plan

            r = self.records[i]
            img = load_image(r.image_path)
            if self.cfg.image_height:
                img = resize_to_height(img, self.cfg.image_height)
            x = self.bb.preprocess(img)
            x.tensors = {k: v.to(self.device) for k, v in x.tensors.items()}
            plan = build_plan(self.bb, r.prompt, x, order=self.cfg.order)
            if len(self._cache) >= self.cache_size:
                self._cache.pop(next(iter(self._cache)))
            self._cache[i] = (x, plan)
        return self._cache[i]

    def batch(self, idx: list[int], plain: bool = False, answers: list[list[int]] | None = None):
        got = [self.get(i) for i in idx]
        plans = [baseline_plan(p) if plain else p for _, p in got]
        return [x for x, _ in got], plans, answers or [self.answers[i] for i in idx]


@functools.lru_cache(maxsize=4)
def epoch_order(n: int, seed: int, epoch: int) -> tuple[int, ...]:
    order = list(range(n))
    random.Random(f"edgevr-train:{seed}:{epoch}").shuffle(order)
    return tuple(order)


def global_batch(step: int, n: int, size: int, seed: int) -> list[int]:
    """The sample indices of optimizer step `step`: a fresh shuffle every epoch, position = step * size."""
    out = []
    for k in range(step * size, (step + 1) * size):
        epoch, j = divmod(k, n)
        out.append(epoch_order(n, seed, epoch)[j])
    return out


def shard(batch: list[int], d: Dist, micro: int, accum: int) -> list[list[int]]:
    """This rank's micro-batches of the global batch."""
    mine = batch[d.rank::d.world]
    return [mine[m * micro:(m + 1) * micro] for m in range(accum) if mine[m * micro:(m + 1) * micro]]


# --- model --------------------------------------------------------------------------------------------------
@dataclass
class Trainable:
    bb: object
    reasoner: torch.nn.Module
    lora: bool

    def named(self) -> dict[str, torch.nn.Parameter]:
        out = {f"reasoner.{k}": p for k, p in self.reasoner.named_parameters()}
        if self.lora:
            out.update({f"lora.{k}": p for k, p in self.bb.model.named_parameters() if "lora_" in k})
        return out

    def params(self) -> list[torch.nn.Parameter]:
        return list(self.named().values())


def build_model(cfg: TrainConfig, d: Dist) -> Trainable:
    from edgevr.backbones import load_backbone
    from edgevr.reasoner import VisualReasoner

    bb = load_backbone(cfg.model, dtype=cfg.dtype, seed=cfg.model_seed)
    torch.manual_seed(cfg.seed)
    reasoner = VisualReasoner.for_backbone(bb, dropout=cfg.reasoner_dropout, order=cfg.order)
    if cfg.stage == 2:
        torch.manual_seed(cfg.seed + 1)
        bb.add_lora(rank=cfg.lora_rank, alpha=cfg.lora_alpha, dropout=cfg.lora_dropout)
        # peft re-derives its adapters' train/eval mode from the wrapped layer's whenever the adapter is
        # re-enabled (after pass 2), so LoRA dropout only trains with the model in train mode (as in peft's
        # own recipes; the backbones' attention dropout is 0)
        bb.model.train()
    elif cfg.stage != 1:
        raise EdgevrError(f"--stage must be 1 or 2, got {cfg.stage}")
    bb.model.to(d.device)
    reasoner.to(d.device).train()
    t = Trainable(bb, reasoner, cfg.stage == 2)
    if d.world > 1:  # identical start everywhere, whatever each rank's RNG did
        for p in t.params():
            torch.distributed.broadcast(p.data, 0)
    return t


def autocast(cfg: TrainConfig, device: torch.device):
    use = cfg.amp == "bf16" or (cfg.amp == "auto" and device.type == "cuda" and torch.cuda.is_bf16_supported())
    if cfg.amp not in ("auto", "bf16", "off"):
        raise EdgevrError(f"--amp must be auto, bf16 or off, got {cfg.amp!r}")
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=use)


# --- checkpoints --------------------------------------------------------------------------------------------
def _fsync_file(path: Path) -> None:
    with open(path, "rb+") as fh:
        os.fsync(fh.fileno())


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_json(path: Path, obj) -> None:
    path.write_text(json.dumps(obj, indent=1) + "\n")


def _save_tensors(path: Path, tensors: dict) -> None:
    from safetensors.torch import save_file

    save_file({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, str(path))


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


def checkpoints(out: str) -> list[Path]:
    root = Path(out) / "checkpoints"
    if not root.is_dir():
        return []
    found = [p for p in root.iterdir() if p.is_dir() and p.name.startswith("step-") and (p / "state.json").is_file()]
    return sorted(found, key=lambda p: int(p.name.split("-")[1]))


def save_checkpoint(cfg: TrainConfig, d: Dist, t: Trainable, opt, sched, step: int) -> Path | None:
    """Atomic: every rank writes its RNG state into a temporary folder, rank 0 the rest, fsync, rename."""
    root = Path(cfg.out) / "checkpoints"
    tmp = root / f".tmp-step-{step}"
    if d.main:
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
    d.barrier()
    rt, rm = rng_state()
    _save_tensors(tmp / f"rng-rank{d.rank}.safetensors", rt)
    _write_json(tmp / f"rng-rank{d.rank}.json", rm)
    d.barrier()
    final = root / f"step-{step}"
    if d.main:
        _save_tensors(tmp / "trainable.safetensors", {k: p for k, p in t.named().items()})
        ot, om = optimizer_to_files(opt)
        _save_tensors(tmp / "optimizer.safetensors", ot)
        _write_json(tmp / "optimizer.json", om)
        _write_json(tmp / "state.json", {"step": step, "world_size": d.world, "scheduler": _json_safe(
            sched.state_dict()), "config": asdict(cfg)})
        for f in tmp.iterdir():
            _fsync_file(f)
        _fsync_dir(tmp)
        if final.exists():
            shutil.rmtree(final)
        os.rename(tmp, final)
        _fsync_dir(root)
        for old in checkpoints(cfg.out)[:-cfg.keep] if cfg.keep > 0 else []:
            shutil.rmtree(old, ignore_errors=True)
    d.barrier()
    return final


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


def load_checkpoint(path: Path, cfg: TrainConfig, d: Dist, t: Trainable, opt, sched) -> int:
    from safetensors.torch import load_file

    state = json.loads((path / "state.json").read_text())
    old = state["config"]
    old_gbs = old["batch_size"] * old["grad_accum"] * state["world_size"]
    if old_gbs != cfg.batch_size * cfg.grad_accum * d.world or old["stage"] != cfg.stage:
        raise EdgevrError(f"{path}: the checkpoint was written with stage {old['stage']} and global batch "
                          f"{old_gbs}; this run has stage {cfg.stage} and global batch "
                          f"{cfg.batch_size * cfg.grad_accum * d.world}")
    weights = load_file(str(path / "trainable.safetensors"))
    named = t.named()
    if set(weights) != set(named):
        raise EdgevrError(f"{path}: trainable tensors do not match this model")
    with torch.no_grad():
        for k, p in named.items():
            p.copy_(weights[k])
    ot = load_file(str(path / "optimizer.safetensors"))
    opt.load_state_dict(optimizer_from_files(ot, json.loads((path / "optimizer.json").read_text())))
    sched.load_state_dict(state["scheduler"])
    rng = path / f"rng-rank{d.rank}.safetensors"
    if not rng.is_file():
        warnings.warn(f"{path}: no RNG state for rank {d.rank} (world size changed); using rank 0's")
        rng = path / "rng-rank0.safetensors"
    set_rng_state(load_file(str(rng)), json.loads(rng.with_suffix(".json").read_text()))
    return int(state["step"])


# --- outputs ------------------------------------------------------------------------------------------------
def save_reasoner_dir(t: Trainable, out_dir: Path, info: dict) -> Path:
    """reasoner.safetensors + reasoner.json (+ lora/ adapter) + train.json, replaced atomically."""
    tmp = out_dir.with_name(out_dir.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    t.reasoner.save(tmp)
    if t.lora:
        t.bb.peft_model.save_pretrained(str(tmp / "lora"))
    _write_json(tmp / "train.json", info)
    if out_dir.exists():
        shutil.rmtree(out_dir)
    os.rename(tmp, out_dir)
    return out_dir


def _truncate_metrics(path: Path, step: int) -> None:
    if path.is_file():
        keep = [line for line in path.read_text().splitlines() if line.strip() and json.loads(line)["step"] <= step]
        path.write_text("".join(line + "\n" for line in keep))


# --- evaluation ---------------------------------------------------------------------------------------------
@torch.no_grad()
def eval_loss(bb, reasoner, ex: Examples, batch_size: int = 4, plain: bool = False, max_batches: int = 0,
              amp=None) -> float:
    """Mean answer-token cross-entropy of the loop (or the plain model, plain=True) over `ex`."""
    from edgevr.loop import two_pass_loss

    was = _eval_mode(bb, reasoner)
    total, n = 0.0, 0
    starts = range(0, len(ex), batch_size)
    for b, s in enumerate(starts):
        if max_batches and b >= max_batches:
            break
        images, plans, answers = ex.batch(list(range(s, min(s + batch_size, len(ex)))), plain=plain)
        with amp or torch.autocast("cpu", enabled=False):
            loss, st = two_pass_loss(bb, reasoner, images, plans, answers, reduction="sum")
        total, n = total + float(loss), n + st["n_tokens"]
    _restore_mode(bb, reasoner, was)
    return total / max(n, 1)


def _eval_mode(bb, reasoner) -> tuple[bool, bool]:
    was = (bb.model.training, reasoner.training if reasoner is not None else False)
    bb.model.eval()
    if reasoner is not None:
        reasoner.eval()
    return was


def _restore_mode(bb, reasoner, was: tuple[bool, bool]) -> None:
    bb.model.train(was[0])
    if reasoner is not None:
        reasoner.train(was[1])


def mcq_accuracy(bb, reasoner, path: str, limit: int, image_height: int, mode: str = "loop",
                 order: str = "image_first", max_new_tokens: int = 8) -> float:
    """Greedy answers of the engine on intentions rows, read with answers.parse_choice."""
    from edgevr.answers import parse_choice
    from edgevr.datasets import load_image, read_intentions, resize_to_height
    from edgevr.runtime import Engine
    from edgevr.synth import format_mcq

    rows = read_intentions(path).records[:limit]
    was = _eval_mode(bb, reasoner)
    eng = Engine(bb, reasoner, order=order)
    hits = 0
    for r in rows:
        img = load_image(r.image_path)
        img = resize_to_height(img, image_height) if image_height else img
        res = eng.answer(img, format_mcq(r.question, r.options), mode=mode, max_new_tokens=max_new_tokens)
        hits += parse_choice(res.answer, r.options) == r.answer
    _restore_mode(bb, reasoner, was)
    return hits / max(len(rows), 1)


# --- the trainer --------------------------------------------------------------------------------------------
def train(cfg: TrainConfig) -> dict:
    """Runs (or resumes) one training run; returns the summary also written to OUT/summary.json."""
    return train_model(cfg)[0]


def train_model(cfg: TrainConfig) -> tuple[dict, Trainable]:
    """train(), also returning the trained model (backbone, reasoner, LoRA) in memory."""
    from transformers import get_cosine_schedule_with_warmup

    from edgevr.datasets import read_train_files

    d = setup_dist()
    if d.device.type == "cuda":
        torch.set_default_device(d.device)
    out = Path(cfg.out)
    if d.main:
        out.mkdir(parents=True, exist_ok=True)
    d.barrier()
    paths, val_path = resolve_data(cfg, d)
    loaded = read_train_files(paths, image_root=cfg.image_root, skip_bad=cfg.skip_bad)
    if loaded.skipped and d.main:
        print(f"edgevr train: skipped {loaded.skipped} bad rows", file=sys.stderr)
    t = build_model(cfg, d)
    ex = Examples(t.bb, loaded.records, cfg, d.device)
    gbs = cfg.batch_size * cfg.grad_accum * d.world
    steps = cfg.steps or max(1, math.ceil(cfg.epochs * len(ex) / gbs))
    warmup = int(cfg.warmup) if cfg.warmup >= 1 else int(cfg.warmup * steps)
    params = t.params()
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = get_cosine_schedule_with_warmup(opt, warmup, steps)
    start = 0
    ckpts = checkpoints(cfg.out)
    if cfg.resume and ckpts:
        start = load_checkpoint(ckpts[-1], cfg, d, t, opt, sched)
    else:
        if cfg.resume and d.main:
            print(f"edgevr train: --resume: no checkpoint in {out / 'checkpoints'}, starting fresh", file=sys.stderr)
        torch.manual_seed(cfg.seed + 1000 * (d.rank + 1))  # dropout streams: per rank, fixed by the seed
    metrics = out / "metrics.jsonl"
    if d.main:
        if start:
            _truncate_metrics(metrics, start)
        elif metrics.exists():
            metrics.unlink()
    amp = autocast(cfg, d.device)

    from tqdm import tqdm

    bar = tqdm(total=steps, initial=start, desc=f"train stage {cfg.stage}", disable=not (d.main and cfg.progress),
               dynamic_ncols=True)
    warned, last, t0 = False, {}, time.time()
    for step in range(start, steps):
        batch = global_batch(step, len(ex), gbs, cfg.seed)
        total_tokens = sum(ex.n_tokens(i) for i in batch)
        loss_sum, hint, patch = accumulate(t, ex, shard(batch, d, cfg.batch_size, cfg.grad_accum), total_tokens, amp)
        grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
        if d.world > 1:
            flat = d.all_reduce_(torch.cat([g.reshape(-1) for g in grads] + [loss_sum.to(grads[0])[None]]))
            loss_sum = flat[-1].double().cpu()
            for p, g in zip(params, torch.split(flat[:-1], [g.numel() for g in grads])):
                p.grad = g.view_as(p).clone()
        grad_norm = float(torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm))
        lr = sched.get_last_lr()[0]
        opt.step()
        sched.step()
        opt.zero_grad(set_to_none=True)
        loss_val = float(loss_sum) / total_tokens
        h = sum(hint) / len(hint) if hint else 0.0
        pn = sum(patch) / len(patch) if patch else 0.0
        ratio = h / pn if pn else 0.0
        last = dict(step=step + 1, loss=loss_val, lr=lr, hint_ratio=ratio, hint_norm=h, patch_norm=pn,
                    grad_norm=grad_norm, tokens=total_tokens, samples=(step + 1) * gbs,
                    epoch=(step + 1) * gbs / len(ex), time_s=round(time.time() - t0, 3))
        if d.main and ((step + 1) % cfg.log_every == 0 or step + 1 == steps):
            with open(metrics, "a") as fh:
                fh.write(json.dumps(last) + "\n")
        if ratio > cfg.hint_warn and not warned and d.main:
            tqdm.write(f"edgevr train: warning: step {step + 1}: hint/patch norm ratio {ratio:.2f} > "
                       f"{cfg.hint_warn}: the hint dwarfs the patch embeddings and the model may learn a "
                       f"shortcut (lower --lr or check the data)", file=sys.stderr)
        warned = ratio > cfg.hint_warn
        bar.set_postfix(loss=f"{loss_val:.4f}", lr=f"{lr:.2e}", ratio=f"{ratio:.3f}", refresh=False)
        bar.update(1)
        if cfg.save_every and (step + 1) % cfg.save_every == 0 and step + 1 < steps:
            save_checkpoint(cfg, d, t, opt, sched, step + 1)
    bar.close()
    if steps > start:
        save_checkpoint(cfg, d, t, opt, sched, steps)
    summary = dict(out=str(out), steps=steps, final=last, skipped_rows=loaded.skipped, world_size=d.world,
                   global_batch=gbs, rank_max_abs_diff=rank_divergence(t, d))
    if d.main:
        if val_path and Path(val_path).is_file():
            vex = Examples(t.bb, read_train_files([val_path], image_root=cfg.image_root,
                                                  skip_bad=cfg.skip_bad).records, cfg, d.device)
            summary["val_loss"] = eval_loss(t.bb, t.reasoner, vex, cfg.batch_size, max_batches=cfg.val_batches,
                                            amp=amp)
            if cfg.mcq_eval:
                summary["val_mcq_acc"] = mcq_accuracy(t.bb, t.reasoner, val_path, cfg.mcq_eval, cfg.image_height,
                                                      order=cfg.order)
        info = dict(model=cfg.model, model_seed=cfg.model_seed, stage=cfg.stage, config=asdict(cfg),
                    **{k: v for k, v in summary.items() if k != "final"})
        save_reasoner_dir(t, out / "reasoner", info)
        _write_json(out / "summary.json", summary)
    d.barrier()
    return summary, t


def accumulate(t: Trainable, ex: Examples, micro_batches: list[list[int]], total_tokens: int, amp) -> tuple:
    """Backward of every micro-batch's summed token loss / total_tokens (the whole global batch's answer
    tokens), so the accumulated .grad is the gradient of the global batch's mean token loss, whatever the
    split. Returns (summed loss, hint norms, patch norms)."""
    from edgevr.loop import two_pass_loss

    loss_sum, hint, patch = torch.zeros((), dtype=torch.float64, device="cpu"), [], []
    for mb in micro_batches:
        images, plans, answers = ex.batch(mb)
        with amp:
            loss, st = two_pass_loss(t.bb, t.reasoner, images, plans, answers, reduction="sum")
        expected = sum(ex.n_tokens(i) for i in mb)
        if st["n_tokens"] != expected:  # the normaliser must count exactly what the loss sums
            raise EdgevrError(f"{st['n_tokens']} answer tokens in the loss, expected {expected}")
        (loss / total_tokens).backward()
        loss_sum += loss.detach().double().cpu()
        if "hint_norm" in st:
            hint.append(st["hint_norm"])
            patch.append(st["patch_norm"])
    return loss_sum, hint, patch


def rank_divergence(t: Trainable, d: Dist) -> float:
    """Largest |p - p_rank0| over the trainable tensors, all ranks (0.0 in one process)."""
    if d.world == 1:
        return 0.0
    flat = torch.cat([p.detach().reshape(-1) for p in t.params()])
    ref = flat.clone()
    torch.distributed.broadcast(ref, 0)
    diff = (flat - ref).abs().max().reshape(1)
    torch.distributed.all_reduce(diff, op=torch.distributed.ReduceOp.MAX)
    return float(diff)


# --- merge --------------------------------------------------------------------------------------------------
def merge(a: str, b: str, out: str, alpha: float = 0.5) -> Path:
    """out = alpha * A + (1 - alpha) * B over the reasoner weights and, when both have one, the LoRA adapter."""
    from safetensors.torch import load_file, save_file

    from edgevr.reasoner import load_reasoner

    ra, rb = load_reasoner(a), load_reasoner(b)
    if asdict(ra.cfg) | {"dropout": 0} != asdict(rb.cfg) | {"dropout": 0}:
        raise EdgevrError(f"merge: {a} and {b} have different reasoner configs")
    sa, sb = ra.state_dict(), rb.state_dict()
    ra.load_state_dict({k: alpha * sa[k] + (1 - alpha) * sb[k] for k in sa})
    la, lb = Path(a) / "lora", Path(b) / "lora"
    if la.is_dir() != lb.is_dir():
        raise EdgevrError(f"merge: only one of {a} and {b} has a LoRA adapter")
    dst = Path(out)
    tmp = dst.with_name(dst.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    ra.save(tmp)
    if la.is_dir():
        ca, cb = (json.loads((p / "adapter_config.json").read_text()) for p in (la, lb))
        if {k: ca.get(k) for k in ("r", "lora_alpha", "target_modules")} != \
                {k: cb.get(k) for k in ("r", "lora_alpha", "target_modules")}:
            raise EdgevrError(f"merge: the LoRA adapters of {a} and {b} differ in rank, alpha or targets")
        wa, wb = (load_file(str(p / "adapter_model.safetensors")) for p in (la, lb))
        if set(wa) != set(wb):
            raise EdgevrError(f"merge: the LoRA adapters of {a} and {b} have different tensors")
        (tmp / "lora").mkdir()
        shutil.copy(la / "adapter_config.json", tmp / "lora" / "adapter_config.json")
        save_file({k: (alpha * wa[k].float() + (1 - alpha) * wb[k].float()).to(wa[k].dtype).contiguous()
                   for k in wa}, str(tmp / "lora" / "adapter_model.safetensors"), metadata={"format": "pt"})
    info = json.loads((Path(a) / "train.json").read_text()) if (Path(a) / "train.json").is_file() else {}
    _write_json(tmp / "train.json", {**{k: info[k] for k in ("model", "model_seed", "stage") if k in info},
                                     "merged": {"a": str(a), "b": str(b), "alpha": alpha}})
    if dst.exists():
        shutil.rmtree(dst)
    os.rename(tmp, dst)
    return dst


# --- sweep --------------------------------------------------------------------------------------------------
@dataclass
class SweepConfig:
    n_lrs: int = 7
    lr_min: float = 1e-5
    lr_max: float = 1e-2
    top: int = 2
    alpha: float = 0.5
    score: str = "val_loss"  # val_loss (lower is better) | mcq (higher is better; ties by val loss)


def sweep_lrs(s: SweepConfig) -> list[float]:
    if s.n_lrs == 1:
        return [s.lr_min]
    lo, hi = math.log10(s.lr_min), math.log10(s.lr_max)
    return [10 ** (lo + (hi - lo) * i / (s.n_lrs - 1)) for i in range(s.n_lrs)]


def sweep(cfg: TrainConfig, s: SweepConfig) -> dict:
    d = setup_dist()
    out = Path(cfg.out)
    if d.main:
        out.mkdir(parents=True, exist_ok=True)
    d.barrier()
    data, val = resolve_data(cfg, d)
    if not val:
        raise EdgevrError("sweep: needs a validation set (--val-data), or --data synthetic")
    if s.score not in ("val_loss", "mcq"):
        raise EdgevrError(f"sweep: --score must be val_loss or mcq, got {s.score!r}")
    mcq = cfg.mcq_eval or (16 if s.score == "mcq" else 0)
    runs = []
    for i, lr in enumerate(sweep_lrs(s)):
        run_cfg = dataclasses.replace(cfg, lr=lr, out=str(out / "runs" / f"lr{i}_{lr:.2e}"), data=",".join(data),
                                      val_data=val, mcq_eval=mcq)
        summary = train(run_cfg)
        runs.append(dict(lr=lr, dir=run_cfg.out, val_loss=summary.get("val_loss"),
                         val_mcq_acc=summary.get("val_mcq_acc"), train_loss=summary["final"].get("loss")))
    result = dict(runs=runs)
    if d.main:
        key = (lambda r: (-(r["val_mcq_acc"] or 0), r["val_loss"])) if s.score == "mcq" else \
            (lambda r: r["val_loss"])
        best = sorted(runs, key=key)[:s.top]
        merged = out / "merged"
        if len(best) >= 2:
            merge(str(Path(best[0]["dir"]) / "reasoner"), str(Path(best[1]["dir"]) / "reasoner"), str(merged),
                  s.alpha)
        else:
            shutil.copytree(Path(best[0]["dir"]) / "reasoner", merged, dirs_exist_ok=True)
        result.update(best=[r["lr"] for r in best], merged=str(merged), **score_dir(cfg, str(merged), val, mcq))
        write_sweep_report(out, runs, result)
    d.barrier()
    return result


def score_dir(cfg: TrainConfig, reasoner_dir: str, val: str, mcq: int) -> dict:
    """Validation loss (and MCQ accuracy) of a saved reasoner directory, on a fresh backbone."""
    from edgevr.backbones import load_backbone
    from edgevr.datasets import read_train
    from edgevr.reasoner import resolve_reasoner

    bb = load_backbone(cfg.model, dtype=cfg.dtype, seed=cfg.model_seed)
    reasoner = resolve_reasoner(reasoner_dir, bb)
    device = next(bb.model.parameters()).device
    reasoner.to(device)
    ex = Examples(bb, read_train(val, image_root=cfg.image_root, skip_bad=cfg.skip_bad).records, cfg, device)
    res = {"merged_val_loss": eval_loss(bb, reasoner, ex, cfg.batch_size, max_batches=cfg.val_batches)}
    if mcq:
        res["merged_val_mcq_acc"] = mcq_accuracy(bb, reasoner, val, mcq, cfg.image_height, order=cfg.order)
    return res


def write_sweep_report(out: Path, runs: list[dict], result: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fmt = (lambda v: "-" if v is None else f"{v:.4f}")
    lines = ["| lr | train loss | val loss | val MCQ acc | kept |", "|---|---|---|---|---|"]
    for r in runs:
        lines.append(f"| {r['lr']:.2e} | {fmt(r['train_loss'])} | {fmt(r['val_loss'])} | {fmt(r['val_mcq_acc'])} "
                     f"| {'yes' if r['lr'] in result['best'] else ''} |")
    lines.append(f"| merged (alpha) | | {fmt(result.get('merged_val_loss'))} | "
                 f"{fmt(result.get('merged_val_mcq_acc'))} | |")
    (out / "sweep.md").write_text("\n".join(lines) + "\n")
    _write_json(out / "sweep.json", result)
    fig, ax = plt.subplots(figsize=(7, 4))
    for r in runs:
        rows = [json.loads(x) for x in (Path(r["dir"]) / "metrics.jsonl").read_text().splitlines() if x.strip()]
        ax.plot([x["step"] for x in rows], [x["loss"] for x in rows], label=f"lr {r['lr']:.1e}")
    ax.set_xlabel("step")
    ax.set_ylabel("train loss (answer tokens)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "loss_curves.png", dpi=100)
    plt.close(fig)


# --- CLI ----------------------------------------------------------------------------------------------------
def _add_config_args(p: argparse.ArgumentParser, cls) -> None:
    for f in fields(cls):
        flag = "--" + f.name.replace("_", "-")
        if f.type in ("bool", bool):
            if f.default:
                p.add_argument("--no-" + f.name.replace("_", "-"), dest=f.name, action="store_const", const=False,
                               default=None)
            else:
                p.add_argument(flag, dest=f.name, action="store_const", const=True, default=None)
            continue
        kind = {"int": int, "float": float}.get(str(f.type), str)
        p.add_argument(flag, dest=f.name, type=kind, default=None, help=f"default: {f.default}")


def _from_args(cls, args, file_values: dict):
    known = {f.name: f for f in fields(cls)}
    values = {k: v for k, v in file_values.items() if k in known}
    values.update({k: getattr(args, k) for k in known if getattr(args, k, None) is not None})
    return cls(**values)


def _read_config(path: str | None, allowed: set[str]) -> dict:
    if not path:
        return {}
    try:
        raw = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise EdgevrError(f"--config {path}: {e}") from None
    raw = {k: v for k, v in raw.items() if not k.startswith("_")}  # "_comment" keys document the recipe
    unknown = set(raw) - allowed
    if unknown:
        raise EdgevrError(f"--config {path}: unknown keys {', '.join(sorted(unknown))}")
    return raw


def cmd_train(args) -> int:
    raw = _read_config(args.config, {f.name for f in fields(TrainConfig)})
    summary = train(_from_args(TrainConfig, args, raw))
    if int(os.environ.get("RANK", "0")) == 0:
        keys = ("steps", "val_loss", "val_mcq_acc", "skipped_rows", "rank_max_abs_diff")
        print(json.dumps({k: summary[k] for k in keys if k in summary} | {
            "loss": summary["final"].get("loss"), "reasoner": str(Path(summary["out"]) / "reasoner")}))
    return 0


def cmd_sweep(args) -> int:
    raw = _read_config(args.config, {f.name for f in fields(TrainConfig)} | {f.name for f in fields(SweepConfig)})
    cfg = _from_args(TrainConfig, args, raw)
    res = sweep(cfg, _from_args(SweepConfig, args, raw))
    if int(os.environ.get("RANK", "0")) == 0:
        print((Path(cfg.out) / "sweep.md").read_text(), end="")
        print(f"merged reasoner: {res.get('merged')}")
    return 0


def cmd_merge(args) -> int:
    if not 0.0 <= args.alpha <= 1.0:
        raise EdgevrError(f"merge: --alpha must be in [0, 1], got {args.alpha}")
    print(merge(args.a, args.b, args.out, args.alpha))
    return 0


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("train", help="train the reasoner (stage 1) or reasoner + LoRA (stage 2)")
    p.add_argument("--config", default=None, help="JSON file of TrainConfig fields; flags override it")
    _add_config_args(p, TrainConfig)
    p.set_defaults(func=cmd_train)

    s = subparsers.add_parser("sweep", help="the paper's learning-rate sweep, top-2 merge")
    s.add_argument("--config", default=None, help="JSON file of TrainConfig and sweep fields")
    _add_config_args(s, TrainConfig)
    _add_config_args(s, SweepConfig)
    s.set_defaults(func=cmd_sweep)

    m = subparsers.add_parser("merge", help="linear interpolation of two reasoner directories: alpha*A + (1-alpha)*B")
    m.add_argument("a")
    m.add_argument("b")
    m.add_argument("--alpha", type=float, default=0.5)
    m.add_argument("--out", required=True)
    m.set_defaults(func=cmd_merge)
