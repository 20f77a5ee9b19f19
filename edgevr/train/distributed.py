"""One process per device: torchrun / accelerate launch set WORLD_SIZE, RANK, LOCAL_RANK; gloo on CPU, nccl on
GPU. The trainable gradients are all-reduced by hand (the frozen backbone never is)."""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch


@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    device: torch.device = torch.device("cpu")

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self):
        if self.world > 1:
            torch.distributed.barrier()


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
    return Dist(rank, world, device)


def broadcast_params(params: list[torch.Tensor], d: Dist) -> None:
    """Rank 0's values everywhere, whatever each rank's RNG did."""
    if d.world > 1:
        for p in params:
            torch.distributed.broadcast(p.data, 0)


def all_reduce_grads(params: list[torch.nn.Parameter], loss_sum: torch.Tensor, d: Dist) -> torch.Tensor:
    """Sums every rank's .grad (a missing one counts as zeros) and loss_sum in one all-reduce; returns the sum."""
    grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
    if d.world == 1:
        return loss_sum
    flat = torch.cat([g.reshape(-1) for g in grads] + [loss_sum.to(grads[0])[None]])
    torch.distributed.all_reduce(flat, op=torch.distributed.ReduceOp.SUM)
    for p, g in zip(params, torch.split(flat[:-1], [g.numel() for g in grads])):
        p.grad = g.view_as(p).clone()
    return flat[-1].double().cpu()


def rank_divergence(params: list[torch.Tensor], d: Dist) -> float:
    """Largest |p - p_rank0| over the trainable tensors, all ranks (0.0 in one process)."""
    if d.world == 1:
        return 0.0
    flat = torch.cat([p.detach().reshape(-1) for p in params])
    ref = flat.clone()
    torch.distributed.broadcast(ref, 0)
    diff = (flat - ref).abs().max().reshape(1)
    torch.distributed.all_reduce(diff, op=torch.distributed.ReduceOp.MAX)
    return float(diff)


def all_ranks(flag: bool, d: Dist) -> bool:
    """True when `flag` is true on every rank."""
    if d.world == 1:
        return flag
    t = torch.tensor([1.0 if flag else 0.0], device=d.device)
    torch.distributed.all_reduce(t, op=torch.distributed.ReduceOp.MIN)
    return bool(t.item())
