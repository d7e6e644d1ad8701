"""Data-parallel training on this machine: torchrun's ranks (`python -m shapeflow_model.distributed`)
started, watched and stopped for the train stage (world_size > 1).

torchrun's agent is started through `pipeline.lifeline`, so the kernel kills it when the process that
called `launch` dies (also by kill -9); each rank is started through it as well (torchrun --no-python), so
a rank dies with its agent in turn. Rank 0's progress lines are relayed, its result read back.
"""

from __future__ import annotations

import collections
import os
import subprocess
import sys
import tempfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from shapeflow_model import FlowConfig, TrainConfig, TrainResult

ROOT = Path(__file__).resolve().parents[1]  # the ranks import this very checkout


def launch(
    points: Mapping[str, Any],
    cfg: TrainConfig,
    flow_cfg: FlowConfig,
    out_dir: str | Path,
    world_size: int,
    resume: bool = True,
    progress: Callable[[int, float, float | None], None] | None = None,
) -> TrainResult:
    """Train with `world_size` ranks on this machine (torchrun; one GPU per rank with nccl when the run is
    on GPUs, gloo on the CPU otherwise) and return rank 0's TrainResult; extra["pids"] names the ranks'
    processes and extra["agent_pid"] torchrun's, all gone when this returns. Rank 0's ConfigError,
    CheckpointError or TrainingError is raised here as itself; any other failure as a TrainingError with
    the ranks' last output."""
    from shapeflow_model import (
        TrainingError,
        check_ranks,
        fused,
        rank_arguments,
        rank_progress,
        read_result,
        save_points,
    )

    check_ranks(cfg, world_size)  # refused before any process starts
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    fused.prepare()  # the CPU engine built here once, not by each rank
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    env.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // world_size)))  # the ranks share the CPU
    with tempfile.TemporaryDirectory(prefix=".ddp-", dir=out_dir) as job:
        job = Path(job)
        result_path = job / "result.pt"
        rank = [sys.executable, "-u", "-m", "shapeflow_model.distributed"]
        rank += rank_arguments(save_points(job / "points.npz", points), out_dir, cfg, flow_cfg, result_path, resume)
        command = [
            *_dies_with(str(os.getpid())),
            *[sys.executable, "-m", "torch.distributed.run", "--standalone", "--nnodes", "1"],
            *["--nproc-per-node", str(world_size), "--no-python", *_dies_with("parent"), *rank],
        ]
        code, agent, ranks, tail = _run(command, env, progress, rank_progress)
        result = read_result(result_path)  # rank 0's error raised as itself
    if code != 0 or result is None:
        raise TrainingError(
            f"data-parallel training ({world_size} ranks) failed: torchrun exited with {code}; the ranks' last "
            f"output:\n{''.join(ranks)[-4000:]}torchrun's:\n{''.join(tail)[-2000:]}"
        )
    result.extra["agent_pid"] = agent
    return result


def _dies_with(parent: str) -> list[str]:
    """The command prefix that runs a program killed by the kernel when process `parent` dies."""
    return [sys.executable, "-m", "pipeline.lifeline", parent]


def _run(command: list[str], env: dict[str, str], progress, parse) -> tuple[int, int, list[str], list[str]]:
    """Run torchrun to its end, relaying rank 0's progress; its exit status, its agent's pid, the ranks'
    last lines (tracebacks: "[rank1]: ...") and torchrun's own, kept apart for an error message."""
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
            step = parse(line)
            if step is None:
                (ranks if line.startswith(("[rank", "rank ")) else tail).append(line)
            elif progress is not None:
                progress(*step)
        code = proc.wait()
    finally:
        _stop(proc)
    return code, proc.pid, list(ranks), list(tail)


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
