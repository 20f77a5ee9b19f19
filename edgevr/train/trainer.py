"""`edgevr train`: Algorithm 1 of the paper.

Per optimizer step: a deterministic global batch of batch_size * grad_accum * world_size samples, sharded over
ranks; each micro-batch goes through edgevr.loop.two_pass_loss (the one definition of the loop) with
reduction="sum" and is divided by the answer-token count of the whole global batch, so any split of the same
global batch (micro-batches, ranks) gives the same gradient. --plain-adapter trains the control instead: LoRA
alone on the plain model's one pass (two_pass_loss on baseline plans, LoRA on). The run writes OUT/metrics.jsonl,
OUT/checkpoints/ (edgevr.train.checkpoint), OUT/reasoner/ (the control: OUT/model, the merged checkpoint) and
OUT/summary.json (written last: a run with one is finished, and --resume on it changes nothing); --resume
continues from the newest intact checkpoint exactly. The run holds OUT/.lock throughout. Every row and image of
the training and validation data is checked before step 1. A step whose loss or gradient is not finite is skipped
(a note on stderr); --max-bad-steps of them in a row stop the run with an error, and a reasoner (or merged model)
with non-finite weights or validation loss is never saved.
"""

from __future__ import annotations

import json
import math
import sys
import time
from contextlib import nullcontext
from dataclasses import asdict
from pathlib import Path

import torch

from edgevr.cliargs import check_fields
from edgevr.errors import EdgevrError
from edgevr.files import lock_dir, write_json
from edgevr.train.checkpoint import (check_resumable, load_checkpoint, pick_checkpoint, save_checkpoint,
                                     save_merged_dir, save_reasoner_dir)
from edgevr.train.config import TrainConfig
from edgevr.train.data import Examples, global_batch, resolve_data, shard
from edgevr.train.distributed import Dist, all_ranks, all_reduce_grads, rank_divergence, setup_dist
from edgevr.train.metrics import append_metrics, eval_loss, mcq_accuracy, read_metrics, truncate_metrics
from edgevr.train.model import Trainable, autocast, build_model, check_mode


def train(cfg: TrainConfig) -> dict:
    """Runs (or resumes) one training run; returns the summary also written to OUT/summary.json."""
    return train_model(cfg)[0]


def accumulate(t: Trainable, ex: Examples, micro_batches: list[list[int]], total_tokens: int, amp,
               hint_max: float = 0.0, hint_weight: float = 1.0) -> tuple:
    """Backward of every micro-batch's summed token loss / total_tokens (the whole global batch's answer
    tokens), so the accumulated .grad is the gradient of the global batch's mean token loss, whatever the
    split; with hint_max > 0, plus hint_weight * relu(hint/patch ratio - hint_max)^2 of each micro-batch's first
    hint, averaged over the micro-batches (the bounded hint). Returns (summed loss, hint norms, patch norms)."""
    from edgevr.loop import two_pass_loss

    loss_sum, hint, patch = torch.zeros((), dtype=torch.float64, device="cpu"), [], []
    for mb in micro_batches:
        images, plans, answers = ex.batch(mb, plain=t.plain)
        with amp:
            loss, st = two_pass_loss(t.bb, t.reasoner, images, plans, answers, reduction="sum", final_lora=t.plain)
        expected = sum(ex.n_tokens(i) for i in mb)
        if st["n_tokens"] != expected:  # the normaliser must count exactly what the loss sums
            raise EdgevrError(f"{st['n_tokens']} answer tokens in the loss, expected {expected}")
        objective = loss / total_tokens
        if hint_max > 0 and "hint_ratio_t" in st:
            objective = objective + hint_weight * torch.relu(st["hint_ratio_t"] - hint_max) ** 2 / len(micro_batches)
        objective.backward()
        loss_sum += loss.detach().double().cpu()
        if "hint_norm" in st:
            hint.append(st["hint_norm"])
            patch.append(st["patch_norm"])
    return loss_sum, hint, patch


def _mean(xs: list[float]) -> float:
    return sum(xs) / len(xs) if xs else 0.0


def _note(text: str) -> None:
    print(f"edgevr train: {text}", file=sys.stderr)


def _finished(out: Path) -> dict | None:
    """The summary of a finished run (OUT/summary.json, written last), or None."""
    try:
        summary = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    return summary if isinstance(summary, dict) and "steps" in summary else None


def load_data(cfg: TrainConfig, d: Dist):
    """(training records Loaded, validation records or None, validation path): every row parsed and every image
    decoded once, before step 1 (--skip-bad drops and counts the bad ones)."""
    from edgevr.datasets import check_images, read_train_files

    paths, val_path = resolve_data(cfg, d)
    loaded = check_images(read_train_files(paths, image_root=cfg.image_root, skip_bad=cfg.skip_bad), cfg.skip_bad,
                          "--data")
    val = None
    if val_path:
        if not Path(val_path).is_file():
            raise EdgevrError(f"--val-data {val_path}: file not found")
        val = check_images(read_train_files([val_path], image_root=cfg.image_root, skip_bad=cfg.skip_bad),
                           cfg.skip_bad, "--val-data")
    return loaded, val, val_path


def train_model(cfg: TrainConfig) -> tuple[dict, Trainable | None]:
    """train(), also returning the trained model (backbone, reasoner, LoRA) in memory (None for a finished run
    that --resume left alone)."""
    check_fields(cfg)
    check_mode(cfg)
    d = setup_dist()
    if d.device.type == "cuda":
        torch.set_default_device(d.device)
    with lock_dir(cfg.out) if d.main else nullcontext():
        d.barrier()
        return _train(cfg, d, Path(cfg.out))


def _train(cfg: TrainConfig, d: Dist, out: Path) -> tuple[dict, Trainable | None]:
    from tqdm import tqdm
    from transformers import get_cosine_schedule_with_warmup

    done = _finished(out) if cfg.resume else None
    if done is not None:
        if d.main:
            _note(f"--resume: {out} is already finished ({done['steps']} steps, summary.json); nothing to do")
        return done, None
    picked = pick_checkpoint(cfg.out, _note if d.main else (lambda _: None)) if cfg.resume else None
    if picked:
        check_resumable(picked[1], cfg, d.world, picked[0])
    elif cfg.resume and d.main:
        _note(f"--resume: no checkpoint in {out / 'checkpoints'}, starting fresh")
    loaded, val, val_path = load_data(cfg, d)
    skipped = loaded.skipped + (val.skipped if val else 0)
    if skipped and d.main:
        _note(f"skipped {skipped} bad rows (--skip-bad)")
    t = build_model(cfg, d)
    ex = Examples(t.bb, loaded.records, cfg, d.device)
    gbs = cfg.batch_size * cfg.grad_accum * d.world
    steps = cfg.steps or max(1, math.ceil(cfg.epochs * len(ex) / gbs))
    warmup = int(cfg.warmup) if cfg.warmup >= 1 else int(cfg.warmup * steps)
    params = t.params()
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = get_cosine_schedule_with_warmup(opt, warmup, steps)
    start = 0
    if picked:
        start = load_checkpoint(picked[0], cfg, d, t, opt, sched)
    else:
        torch.manual_seed(cfg.seed + 1000 * (d.rank + 1))  # dropout streams: per rank, fixed by the seed
    metrics = out / "metrics.jsonl"
    if d.main:
        (out / "summary.json").unlink(missing_ok=True)  # the run is not finished until it writes a new one
        if start:
            truncate_metrics(metrics, start)
        elif metrics.exists():
            metrics.unlink()
    amp = autocast(cfg, d.device)

    bar = tqdm(total=steps, initial=start, desc="train plain+adapter" if t.plain else f"train stage {cfg.stage}",
               disable=not (d.main and cfg.progress), dynamic_ncols=True)
    last = (read_metrics(metrics) or [{}])[-1] if start and d.main and metrics.is_file() else {}
    warned, t0, bad_run, bad_steps = False, time.time(), 0, 0
    for step in range(start, steps):
        batch = global_batch(step, len(ex), gbs, cfg.seed)
        total_tokens = sum(ex.n_tokens(i) for i in batch)
        loss_sum, hint, patch = accumulate(t, ex, shard(batch, d, cfg.batch_size, cfg.grad_accum), total_tokens, amp,
                                           cfg.hint_max, cfg.hint_weight)
        loss_sum = all_reduce_grads(params, loss_sum, d)
        grad_norm = float(torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm))
        lr = sched.get_last_lr()[0]
        loss_val = float(loss_sum) / total_tokens
        h, pn = _mean(hint), _mean(patch)
        # an overflowing hint (a diverged reasoner whose layer norms still give a finite loss) counts too; every
        # rank skips the same steps
        finite = all_ranks(math.isfinite(loss_val) and math.isfinite(grad_norm) and math.isfinite(h), d)
        if finite:
            opt.step()
        sched.step()
        opt.zero_grad(set_to_none=True)
        if not finite:
            bad_run, bad_steps = bad_run + 1, bad_steps + 1
            what = ", ".join(f"{name} {v}" for name, v in (("loss", loss_val), ("gradient norm", grad_norm),
                                                           ("hint norm", h)) if not math.isfinite(v)) or "another rank"
            if bad_run >= cfg.max_bad_steps:
                raise EdgevrError(f"step {step + 1}: not finite for {bad_run} steps in a row ({what}); stopping, "
                                  f"nothing saved (lower --lr, check the data, or raise --max-bad-steps)")
            if d.main:
                tqdm.write(f"edgevr train: warning: step {step + 1}: not finite ({what}); step skipped ({bad_run} in "
                           f"a row, --max-bad-steps {cfg.max_bad_steps})", file=sys.stderr)
            bar.update(1)
            continue
        bad_run = 0
        ratio = h / pn if pn else 0.0
        last = dict(step=step + 1, loss=loss_val, lr=lr, hint_ratio=ratio, hint_norm=h, patch_norm=pn,
                    grad_norm=grad_norm, tokens=total_tokens, samples=(step + 1) * gbs,
                    epoch=(step + 1) * gbs / len(ex), time_s=round(time.time() - t0, 3))
        if d.main and ((step + 1) % cfg.log_every == 0 or step + 1 == steps):
            append_metrics(metrics, last)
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
    if bad_run:
        raise EdgevrError(f"the run ended on {bad_run} skipped non-finite step(s): the weights it would save give "
                          f"them; nothing saved (lower --lr or check the data)")
    bad = [k for k, p in t.named().items() if not torch.isfinite(p).all()]
    if bad:
        raise EdgevrError(f"the trained weights hold NaN or infinite values ({bad[0]}); nothing saved (lower --lr)")
    if steps > start:
        save_checkpoint(cfg, d, t, opt, sched, steps)
    summary = dict(out=str(out), steps=steps, final=last, skipped_rows=skipped, skipped_steps=bad_steps,
                   world_size=d.world, global_batch=gbs, rank_max_abs_diff=rank_divergence(t.params(), d),
                   trainable_params=sum(p.numel() for p in params))
    if d.main:
        summary.update(validate(cfg, t, val, val_path, d, amp))
        bad = [k for k in ("val_loss", "val_mcq_acc") if k in summary and not math.isfinite(summary[k])]
        if bad:
            raise EdgevrError(f"{bad[0]} is {summary[bad[0]]}; the {'model' if t.plain else 'reasoner'} is not "
                              f"saved (lower --lr)")
        if t.plain:
            save_merged_dir(t, out / "model")
            summary.update(merged_mcq(cfg, out / "model", val, val_path, d))
        else:
            info = dict(model=cfg.model, model_seed=cfg.model_seed, stage=cfg.stage, config=asdict(cfg),
                        **{k: v for k, v in summary.items() if k != "final"})
            save_reasoner_dir(t, out / "reasoner", info)
        write_json(out / "summary.json", summary)
    d.barrier()
    return summary, t


def validate(cfg: TrainConfig, t: Trainable, val, val_path: str | None, d: Dist, amp) -> dict:
    """val_loss (and val_mcq_acc with --mcq-eval) on the validation records (load_data), when there are some."""
    if val is None:
        return {}
    vex = Examples(t.bb, val.records, cfg, d.device)
    res = {"val_loss": eval_loss(t.bb, t.reasoner, vex, cfg.batch_size, plain=t.plain, max_batches=cfg.val_batches,
                                 amp=amp, final_lora=t.plain)}
    if cfg.mcq_eval and not t.plain:  # the control's: its merged checkpoint's (merged_mcq)
        res["val_mcq_acc"] = mcq_accuracy(t.bb, t.reasoner, cfg.mcq_data or val_path, cfg.mcq_eval,
                                          cfg.image_height, order=cfg.order, max_new_tokens=cfg.mcq_tokens,
                                          pass2_layout=cfg.pass2_layout)
    return res


def merged_mcq(cfg: TrainConfig, model_dir: Path, val, val_path: str | None, d: Dist) -> dict:
    """The plain+adapter control's val_mcq_acc (--mcq-eval): the plain engine on its saved merged checkpoint (the
    engines run the plain model with LoRA off)."""
    if val is None or not cfg.mcq_eval:
        return {}
    from edgevr.backbones import load_backbone

    bb = load_backbone(str(model_dir), dtype=cfg.dtype, device=str(d.device))
    return {"val_mcq_acc": mcq_accuracy(bb, None, cfg.mcq_data or val_path, cfg.mcq_eval, cfg.image_height,
                                        mode="baseline", order=cfg.order, max_new_tokens=cfg.mcq_tokens)}
