"""Data-parallel training over processes and GPUs (torch.distributed), and its torchrun entry.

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
and the training loop runs exactly as it does without this module.

Launch: `torchrun --standalone --nproc-per-node N -m shapeflow_model.distributed --points P.npz --out-dir D`
(`main`; `save_points` writes P.npz), or `launch(...)` from Python (what the pipeline's train stage does
for world_size > 1): it runs that command, relays rank 0's progress and returns rank 0's TrainResult.
Backend: nccl, one GPU per rank (cuda:LOCAL_RANK), when CUDA is present and TrainConfig.device is not
"cpu"; else gloo on the CPU.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from datetime import timedelta
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import Tensor

from . import fused
from .checkpoint import save_checkpoint
from .config import FlowConfig, TrainConfig, check_world_size
from .deformer import Deformer, resolve_device
from .errors import CheckpointError, ConfigError, ShapeFlowError, TrainingError
from .lifeline import die_with_parent

# A collective waits this long for the other ranks (rank 0's validation keeps them waiting).
TIMEOUT = timedelta(hours=1)
PROGRESS = "shapeflow-progress "  # rank 0's progress lines on stdout, for `launch`
ERRORS = {cls.__name__: cls for cls in (ConfigError, CheckpointError, TrainingError, ShapeFlowError)}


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


# ------------------------------------------------------------------------------------------ files
def save_points(path: str | Path, points: Mapping[str, Any]) -> Path:
    """{shape_id: (N, 3) points} -> one .npz (ids kept as they are, any characters)."""
    path = Path(path)
    ids = [str(s) for s in points]
    arrays = {f"p{k}": np.asarray(points[s], np.float32) for k, s in enumerate(points)}
    with open(path, "wb") as fh:
        np.savez(fh, ids=np.array(ids, dtype=str), **arrays)
    return path


def load_points(path: str | Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as data:
        return {str(sid): data[f"p{k}"] for k, sid in enumerate(data["ids"].tolist())}


def _result_record(result: Any) -> dict[str, Any]:
    return {
        "best_checkpoint": str(result.best_checkpoint),
        "last_checkpoint": str(result.last_checkpoint),
        "latents": {sid: torch.from_numpy(np.asarray(v)) for sid, v in result.latents.items()},
        "train_ids": list(result.train_ids),
        "val_ids": list(result.val_ids),
        "loss_history": list(result.loss_history),
        "val_history": list(result.val_history),
        "best": result.best,
        "steps_done": result.steps_done,
        "seconds": result.seconds,
        "resumed_from": result.resumed_from,
        "extra": dict(result.extra),
    }


def _result_from_record(data: dict[str, Any]):
    from .training import TrainResult

    fields = {f.name: data[f.name] for f in dataclasses.fields(TrainResult)}  # not save_checkpoint's stamp
    fields["best_checkpoint"], fields["last_checkpoint"] = Path(data["best_checkpoint"]), Path(data["last_checkpoint"])
    fields["latents"] = {sid: v.numpy().astype(np.float32) for sid, v in data["latents"].items()}
    return TrainResult(**fields)


# ---------------------------------------------------------------------------------- the torchrun entry
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m shapeflow_model.distributed",
        description="Train a deformation space; under torchrun, data-parallel over its ranks.",
    )
    p.add_argument("--points", required=True, help=".npz of {shape_id: (N, 3) points} (distributed.save_points)")
    p.add_argument("--out-dir", required=True, help="run folder: last.pt, best.pt (resumed from when present)")
    p.add_argument("--preset", default="light", choices=sorted(TrainConfig.PRESETS), help="model preset")
    p.add_argument("--train", default="{}", help="TrainConfig overrides of the preset, JSON: '{\"steps\": 1000}'")
    p.add_argument("--flow", default="{}", help="FlowConfig overrides of the preset, JSON")
    p.add_argument("--no-resume", action="store_true", help="train anew even if out-dir holds last.pt")
    p.add_argument("--result", default=None, help="rank 0 writes its TrainResult (or its error) here (torch file)")
    p.add_argument("--progress", action="store_true", help=f"rank 0 prints '{PROGRESS.strip()} JSON' every step")
    return p


def _configs(args: argparse.Namespace) -> tuple[TrainConfig, FlowConfig]:
    try:
        train, flow = json.loads(args.train), json.loads(args.flow)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"--train / --flow must be JSON objects ({exc})") from exc
    return TrainConfig.preset(args.preset, **train), FlowConfig.preset(args.preset, **flow)


def main(argv: list[str] | None = None) -> int:
    from .training import train_deformation_space

    args = _parser().parse_args(argv)
    die_with_parent(os.getppid())  # the kernel kills this rank when torchrun's agent dies
    shard, rank = SINGLE, int(os.environ.get("RANK", "0"))
    try:
        train_cfg, flow_cfg = _configs(args)
        check_world_size(train_cfg.batch_pairs, int(os.environ.get("WORLD_SIZE", "1")))
        shard = setup(train_cfg.device)
        every = max(1, train_cfg.steps // 20)

        def progress(step: int, loss: float, val: float | None) -> None:
            if args.progress:
                print(PROGRESS + json.dumps({"step": step, "loss": loss, "val": val}), flush=True)
            elif step % every == 0 or step == train_cfg.steps:
                print(f"step {step}/{train_cfg.steps}: loss {loss:.5g}" + (f", val {val:.4f}" if val else ""))

        result = train_deformation_space(
            load_points(args.points),
            train_cfg,
            flow_cfg,
            args.out_dir,
            resume=not args.no_resume,
            progress=progress if shard.is_writer else None,
        )
        pids = [os.getpid()]
        if shard.active:
            pids = [None] * shard.world_size
            dist.all_gather_object(pids, os.getpid())
        shard.barrier()  # every rank ends after rank 0's last write
        result.extra.update(
            world_size=shard.world_size,
            pids=pids,
            device=str(shard.train_device(train_cfg.device)),
            backend=dist.get_backend() if shard.active else None,
        )
        if shard.is_writer:
            if args.result:
                save_checkpoint(args.result, _result_record(result))
            print(f"trained {result.steps_done} steps on {shard.world_size} rank(s); best: {result.best_checkpoint}")
        return 0
    except ShapeFlowError as exc:
        print(f"rank {rank}: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
        if rank == 0 and args.result:
            save_checkpoint(args.result, {"error": type(exc).__name__, "message": str(exc)})
        return 1
    finally:
        teardown()


# ------------------------------------------------------------------------------------- the launcher
# Runs argv[2:] (exec: same pid) after asking the kernel to SIGKILL it when its parent (pid argv[1]) dies;
# torchrun's agent started so cannot outlive the process that launched it (its ranks die with it in turn).
def launch(
    points: Mapping[str, Any],
    cfg: TrainConfig,
    flow_cfg: FlowConfig,
    out_dir: str | Path,
    world_size: int,
    resume: bool = True,
    progress: Callable[[int, float, float | None], None] | None = None,
):
    """Train with `world_size` ranks on this machine (torchrun; one GPU per rank with nccl when the run is
    on GPUs, gloo on the CPU otherwise) and return rank 0's TrainResult; extra["pids"] names the ranks'
    processes and extra["agent_pid"] torchrun's, all gone when this returns. Rank 0's ConfigError,
    CheckpointError or TrainingError is raised here as itself; any other failure as a TrainingError with
    the ranks' last output."""
    check_world_size(cfg.batch_pairs, world_size)
    if wants_cuda(cfg.device) and torch.cuda.device_count() < world_size:
        raise ConfigError(f"world_size {world_size} but {torch.cuda.device_count()} GPU(s) visible (one per rank)")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    fused.prepare()  # the CPU engine built here once, not by each rank
    env = dict(os.environ)
    # The ranks import this very package, and share the CPU when they train on it.
    env["PYTHONPATH"] = os.pathsep.join([str(Path(__file__).resolve().parents[1]), env.get("PYTHONPATH", "")])
    env.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // world_size)))
    with tempfile.TemporaryDirectory(prefix=".ddp-", dir=out_dir) as job:
        job = Path(job)
        result_path = job / "result.pt"
        command = [
            sys.executable,
            "-m",
            "shapeflow_model.lifeline",
            str(os.getpid()),  # dies with this process
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--standalone",
            "--nnodes",
            "1",
            "--nproc-per-node",
            str(world_size),
            "-m",
            "shapeflow_model.distributed",
            "--points",
            str(save_points(job / "points.npz", points)),
            "--out-dir",
            str(out_dir),
            "--train",
            json.dumps(cfg.to_dict()),
            "--flow",
            json.dumps(flow_cfg.to_dict()),
            "--result",
            str(result_path),
            "--progress",
            *([] if resume else ["--no-resume"]),
        ]
        # The ranks' own lines (tracebacks: "[rank1]: ...") and torchrun's, kept apart for the error message.
        ranks: collections.deque[str] = collections.deque(maxlen=30)
        tail: collections.deque[str] = collections.deque(maxlen=12)
        proc = subprocess.Popen(
            command,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            text=True,
            env=env,
            start_new_session=True,
        )
        try:
            for line in proc.stdout:
                if line.startswith(PROGRESS):
                    if progress is not None:
                        rec = json.loads(line[len(PROGRESS) :])
                        progress(rec["step"], rec["loss"], rec["val"])
                else:
                    (ranks if line.startswith(("[rank", "rank ")) else tail).append(line)
            code = proc.wait()
        finally:
            _stop(proc)
        data = torch.load(result_path, weights_only=True) if result_path.is_file() else None
    if data is not None and "error" in data:
        raise ERRORS.get(data["error"], TrainingError)(data["message"])
    if code != 0 or data is None:
        raise TrainingError(
            f"data-parallel training ({world_size} ranks) failed: torchrun exited with {code}; the ranks' last "
            f"output:\n{''.join(ranks)[-4000:]}torchrun's:\n{''.join(tail)[-2000:]}"
        )
    result = _result_from_record(data)
    result.extra["agent_pid"] = proc.pid
    return result


def _stop(proc: subprocess.Popen) -> None:
    """Stop torchrun's agent if it still runs (an interrupt here): SIGTERM lets it stop its ranks."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()  # its ranks die with it (their parent-death signal)
            proc.wait()
    if proc.stdout is not None:
        proc.stdout.close()


if __name__ == "__main__":
    sys.exit(main())
