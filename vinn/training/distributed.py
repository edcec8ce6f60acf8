"""Data-parallel training under `torchrun`: each process takes its share of every global
batch and the gradients are averaged before each step, so N processes follow the one-process
schedule for the same global batch (its learning rate, epochs and checkpoints).

Gradients are averaged by hand, one flat all-reduce a step, rather than by wrapping the
network in DistributedDataParallel: the take codes are a second module indexed per pair,
and one averaging of every parameter's gradient keeps both in step."""
from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class Ranks:
    """This process's place: rank 0 of 1 when not under torchrun."""

    rank: int = 0
    size: int = 1

    @property
    def main(self) -> bool:
        """The process that validates, logs and writes checkpoints."""
        return self.rank == 0


def setup() -> Ranks:
    """Join torchrun's process group (gloo on CPU, NCCL where CUDA is) or run alone."""
    size = int(os.environ.get("WORLD_SIZE", "1"))
    if size <= 1:
        return Ranks()
    if not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return Ranks(dist.get_rank(), dist.get_world_size())


def average_gradients(params: list[torch.nn.Parameter], ranks: Ranks) -> None:
    """Every process's gradients replaced by their mean over the processes."""
    if ranks.size == 1:
        return
    grads = [p.grad for p in params if p.grad is not None]
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat)
    flat /= ranks.size
    offset = 0
    for g in grads:
        g.copy_(flat[offset:offset + g.numel()].view_as(g))
        offset += g.numel()


def mean(value: float, ranks: Ranks) -> float:
    """A figure (a loss) averaged over the processes."""
    if ranks.size == 1:
        return value
    t = torch.tensor([value], dtype=torch.float64)
    dist.all_reduce(t)
    return float(t) / ranks.size


def largest_difference(params: list[torch.nn.Parameter], ranks: Ranks) -> float:
    """How far any process's parameters are from rank 0's (0 while they train as one)."""
    if ranks.size == 1:
        return 0.0
    flat = torch.cat([p.detach().reshape(-1) for p in params])
    ref = flat.clone()
    dist.broadcast(ref, 0)
    diff = torch.tensor([float((flat - ref).abs().max())], dtype=torch.float64)
    dist.all_reduce(diff, op=dist.ReduceOp.MAX)
    return float(diff)


def rank0_says(flag: bool, ranks: Ranks) -> bool:
    """Rank 0's answer for every process (a wall-time budget read off rank 0's clock, so
    that all stop at the same batch)."""
    if ranks.size == 1:
        return flag
    t = torch.tensor([float(flag)])
    dist.broadcast(t, 0)
    return bool(t)


def barrier(ranks: Ranks) -> None:
    """Wait for every process (rank 0 writing a checkpoint, the others waiting for it)."""
    if ranks.size > 1:
        dist.barrier()


def teardown(ranks: Ranks) -> None:
    """Leave the group together: a process that destroyed it while its peer was still
    sending had gloo abort the peer at exit (SIGABRT, about one run in three)."""
    if ranks.size > 1 and dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()
