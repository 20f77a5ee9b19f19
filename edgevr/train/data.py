"""What the trainer feeds the loop: records -> (image, Plan, answer ids), and the deterministic order of the
samples (a global batch per optimizer step, sharded over ranks)."""

from __future__ import annotations

import functools
import random
from pathlib import Path

import torch

from edgevr.cliargs import parse_size
from edgevr.sequence import ORIGINAL, Plan, build_plan
from edgevr.train.config import TrainConfig
from edgevr.train.distributed import Dist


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


def baseline_plan(plan: Plan) -> Plan:
    """The plain model as a Plan two_pass_loss understands: 'pass 2' is pass 1 with the original image(s)."""
    k = len(plan.pass2_images) // 2 if plan.prefix_reuse else len(plan.pass2_images)
    return Plan(plan.pass1_ids, list(plan.pass1_ids), [ORIGINAL] * max(k, 1), needs_reasoner=False,
                reuse=len(plan.pass1_ids))


def duplicate_plan(plan: Plan) -> Plan:
    """The duplicate_image ablation's plan of a loop plan: pass 2's layout with the original image(s) in every span
    (what the untrained loop sees: its zero unmerger adds no hint)."""
    return Plan(plan.pass1_ids, plan.pass2_ids, [ORIGINAL] * len(plan.pass2_images), needs_reasoner=False,
                reuse=plan.reuse)


class Examples:
    """Records -> (ImageInput, Plan, answer ids), preprocessed lazily and cached."""

    def __init__(self, bb, records, cfg: TrainConfig, device=torch.device("cpu"), cache: int = 4096):
        self.bb, self.records, self.cfg, self.device, self.cache_size = bb, records, cfg, device, cache
        eos = bb.tokenizer.eos_token_id
        self.answers = [bb.encode_user_text(r.answer)[:cfg.max_answer_tokens] + ([eos] if eos is not None else [])
                        for r in records]
        self._cache: dict[int, tuple] = {}

    def __len__(self) -> int:
        return len(self.records)

    def n_tokens(self, i: int) -> int:
        return len(self.answers[i])

    def get(self, i: int):
        if i not in self._cache:
            from edgevr.datasets import load_image, resize_to_height

            r = self.records[i]
            xs = []
            for path in r.image_paths:
                img = load_image(path)
                if self.cfg.image_height:
                    img = resize_to_height(img, self.cfg.image_height)
                x = self.bb.preprocess(img)
                x.tensors = {k: v.to(self.device) for k, v in x.tensors.items()}
                xs.append(x)
            x = xs[0] if len(xs) == 1 else xs
            plan = build_plan(self.bb, r.prompt, xs, order=self.cfg.order, pass2_layout=self.cfg.pass2_layout,
                              ablation="self_hint" if self.cfg.self_hint else None)
            if len(self._cache) >= self.cache_size:
                self._cache.pop(next(iter(self._cache)))
            self._cache[i] = (x, plan)
        return self._cache[i]

    def batch(self, idx: list[int], plain: bool = False, answers: list[list[int]] | None = None):
        """(images, plans, answer ids) of the samples idx; `answers` replaces their targets."""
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
