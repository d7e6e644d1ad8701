"""The collectives of data-parallel training (torch.distributed): this process's `Shard` of the process
group and its hooks, which the training loop calls at every step.

N ranks train what one process trains with the same global batch and seed (the same losses up to float
rounding; with an adaptive solver up to its tolerance, since each rank's step-size control sees its share):
- every rank draws the whole global pair batch and its points from the shared seeded generator (so the
  generator, and what a checkpoint keeps of it, is one process's) and keeps its share of the pairs,
  `batch_pairs / world_size` of them (`Shard.rows`; batch_pairs must be a multiple of world_size);
- the network is wrapped in DistributedDataParallel, which averages its gradients over the ranks during the
  backward pass; the latent table (small: shapes x c) is held whole by every rank and its gradient is
  all-reduced and averaged the same way after it (`Shard.average_grads`); every rank's loss is the mean over
  its share, so the averages are the global batch's gradients, every rank's Adam step is the same and the
  replicas stay equal;
- the loss recorded is the global batch's (`Shard.mean`), and a time budget is crossed when any rank
  crosses it (`Shard.any`), so the non-finite check and the stop decide the same on every rank;
- rank 0 alone writes checkpoints and runs the validation, and sends its result to the others, who wait for
  it (`Shard.on_writer`): every rank keeps the same best and history; a resume reads last.pt on every rank.

One process (no process group, or a group of one) is `SINGLE`: every method hands its input back unchanged
and the training loop runs exactly as it does without this module. Backend (`setup`): nccl, one GPU per
rank (cuda:LOCAL_RANK), when CUDA is present and TrainConfig.device is not "cpu"; else gloo on the CPU.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import timedelta
from typing import Any

import torch
import torch.distributed as dist
from torch import Tensor

from .config import TrainConfig, check_world_size
from .deformer import Deformer, resolve_device
from .errors import ConfigError, TrainingError

# A collective waits this long for the other ranks (rank 0's validation keeps them waiting).
TIMEOUT = timedelta(hours=1)


@dataclass(frozen=True)
class Shard:
    """This process's part of a data-parallel run: its rank, the world size and its device (None: one
    process, TrainConfig.device decides)."""

    rank: int = 0
    world_size: int = 1
    device: torch.device | None = None
    _calls: dict[str, int] = field(default_factory=dict, compare=False, repr=False)  # DDP forwards this step

    @property
    def active(self) -> bool:
        return self.world_size > 1

    @property
    def is_writer(self) -> bool:
        """Rank 0: the one that writes checkpoints and validates."""
        return self.rank == 0

    def check(self, cfg: TrainConfig) -> None:
        check_world_size(cfg.batch_pairs, self.world_size)
        if self.device is not None and cfg.device != "auto" and torch.device(cfg.device).type != self.device.type:
            raise ConfigError(f"TrainConfig.device {cfg.device!r}: this data-parallel rank runs on {self.device}")

    def train_device(self, name: str) -> torch.device:
        return resolve_device(name) if self.device is None else self.device

    def wrap(self, model: Deformer) -> Callable[..., Any]:
        """The training loss's one call of the network: `model.forward` (the pair, and the hub points when
        asked), or `model` in DistributedDataParallel, which averages the network's gradients over the
        ranks in the backward pass."""
        if not self.active:
            return model.forward
        from torch.nn.parallel import DistributedDataParallel

        ids = [self.device.index] if self.device.type == "cuda" else None
        # A curl field h = curl g never sees the bias of g's output layer: its gradient does not exist (one
        # process: Adam skips it), and DDP must be told to look for parameters without one.
        ddp = DistributedDataParallel(model, device_ids=ids, find_unused_parameters=model.cfg.divergence_free)
        calls = self._calls
        calls["forwards"] = 0

        def count(module, args) -> None:
            calls["forwards"] += 1

        ddp.register_forward_pre_hook(count)
        return ddp

    def rows(self, batch_pairs: int, *tensors: Tensor | None) -> tuple[Tensor | None, ...]:
        """This rank's rows of tensors laid out as a global pair batch (2 B rows: the B pairs' first shapes,
        then their partners): its B / world_size pairs, both rows of each; None passes through."""
        if not self.active:
            return tensors
        per = batch_pairs // self.world_size
        k = torch.arange(self.rank * per, (self.rank + 1) * per)
        idx = torch.cat((k, k + batch_pairs))
        return tuple(None if t is None else t[idx.to(t.device)] for t in tensors)

    def mean(self, value: Tensor) -> Tensor:
        """The mean of a (detached) tensor over the ranks: each rank's loss -> the global batch's."""
        if not self.active:
            return value
        total = value.detach().clone()
        dist.all_reduce(total)
        return total / self.world_size

    def average_grads(self, *params: Tensor) -> None:
        """All-reduce and average the gradients of `params` (the latent table), as DDP does the network's."""
        if not self.active:
            return
        forwards, self._calls["forwards"] = self._calls.get("forwards", 1), 0
        if forwards != 1:
            # DDP averages the network's gradients only for a backward that follows one call of its forward.
            raise TrainingError(
                f"a data-parallel training step must call the network exactly once through the DDP wrapper "
                f"(the training loop's `run.net`, Deformer.forward), not {forwards} times: otherwise its "
                f"gradients are not averaged over the ranks"
            )
        for p in params:
            if p.grad is None:
                p.grad = torch.zeros_like(p)
            dist.all_reduce(p.grad)
            p.grad.div_(self.world_size)

    def any(self, flag: bool) -> bool:
        """Whether `flag` holds on any rank (a time budget: every rank stops after the same step)."""
        if not self.active:
            return bool(flag)
        t = torch.tensor([1 if flag else 0], device=self.device)
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return bool(t.item())

    def on_writer(self, fn: Callable[[], Any]) -> Any:
        """fn() on rank 0, its result (tensors on the CPU) sent to every rank; the others wait for it."""
        if not self.active:
            return fn()
        box = [_to_cpu(fn()) if self.is_writer else None]
        dist.broadcast_object_list(box, src=0, device=self.device if self.device.type == "cuda" else None)
        return box[0]

    def writer(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        """fn on rank 0, a function that does nothing on the others (checkpoint writes)."""
        return fn if self.is_writer else (lambda *args, **kwargs: None)

    def barrier(self) -> None:
        if self.active:
            dist.barrier(device_ids=[self.device.index] if self.device.type == "cuda" else None)


SINGLE = Shard()


def _to_cpu(obj: Any) -> Any:
    if isinstance(obj, Tensor):
        return obj.detach().cpu()
    if isinstance(obj, tuple | list):
        return type(obj)(_to_cpu(v) for v in obj)
    if isinstance(obj, dict):
        return {k: _to_cpu(v) for k, v in obj.items()}
    return obj


def current() -> Shard:
    """This process's shard of the process group in place (torchrun's, `setup`'s or the caller's own);
    SINGLE when there is none or it has one rank."""
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return SINGLE
    if "nccl" in str(dist.get_backend()):
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", torch.cuda.current_device())))
    else:
        device = torch.device("cpu")
    return Shard(dist.get_rank(), dist.get_world_size(), device)


def shard_for(cfg: TrainConfig) -> Shard:
    """`current()`, checked against `cfg` (batch_pairs a multiple of the world size, the device)."""
    shard = current()
    shard.check(cfg)
    return shard


def wants_cuda(device: str) -> bool:
    """Whether ranks of a run with TrainConfig.device `device` train on GPUs (nccl)."""
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ConfigError(f"TrainConfig.device {device!r} but CUDA is not available")
        return True
    return device == "auto" and torch.cuda.is_available()


def setup(device: str = "auto") -> Shard:
    """Join the process group torchrun describes (WORLD_SIZE, RANK, LOCAL_RANK, MASTER_ADDR/PORT): nccl on
    cuda:LOCAL_RANK when the ranks train on GPUs, else gloo. One process (no WORLD_SIZE, or 1): SINGLE."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return SINGLE
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if wants_cuda(device):
        if local >= torch.cuda.device_count():
            raise ConfigError(
                f"rank {rank}: LOCAL_RANK {local} but {torch.cuda.device_count()} GPU(s) visible (one GPU per rank)"
            )
        dev = torch.device("cuda", local)
        torch.cuda.set_device(dev)
        dist.init_process_group("nccl", timeout=TIMEOUT, device_id=dev)
    else:
        dev = torch.device("cpu")
        dist.init_process_group("gloo", timeout=TIMEOUT)
    return Shard(rank, world, dev)


def teardown() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()
