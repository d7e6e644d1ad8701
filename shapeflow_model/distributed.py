"""Data-parallel training's torchrun entry: `python -m shapeflow_model.distributed`, one process per rank.

    torchrun --standalone --nproc-per-node N -m shapeflow_model.distributed --points P.npz --out-dir D

trains what `train_deformation_space` trains in one process, data-parallel over the N ranks (the
collectives: `shapeflow_model._impl.collectives`); `save_points` writes P.npz. Rank 0 writes the
checkpoints and, with --result, its TrainResult (or its error) for `read_result`; with --progress it prints
its progress for `rank_progress`. A launcher checks its configs with `check_ranks` before it starts the
ranks, and gives each `rank_arguments`. The pipeline's train stage starts it for world_size > 1 through
`pipeline.data_parallel.launch`, which also makes the ranks die with it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist

from ._impl.checkpoint import save_checkpoint
from ._impl.collectives import SINGLE, setup, teardown, wants_cuda
from ._impl.config import FlowConfig, TrainConfig, check_world_size
from ._impl.errors import CheckpointError, ConfigError, ShapeFlowError, TrainingError
from ._impl.training import TrainResult, train_deformation_space

PROGRESS = "shapeflow-progress "  # rank 0's progress lines on stdout (--progress)
ERRORS = {cls.__name__: cls for cls in (ConfigError, CheckpointError, TrainingError, ShapeFlowError)}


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


def read_result(path: str | Path) -> TrainResult | None:
    """Rank 0's TrainResult from its --result file; its ConfigError, CheckpointError or TrainingError raised
    as itself; None when the file is not there (rank 0 did not get that far)."""
    path = Path(path)
    if not path.is_file():
        return None
    data = torch.load(path, weights_only=True)
    if "error" in data:
        raise ERRORS.get(data["error"], TrainingError)(data["message"])
    fields = {f.name: data[f.name] for f in dataclasses.fields(TrainResult)}  # not save_checkpoint's stamp
    fields["best_checkpoint"], fields["last_checkpoint"] = Path(data["best_checkpoint"]), Path(data["last_checkpoint"])
    fields["latents"] = {sid: v.numpy().astype(np.float32) for sid, v in data["latents"].items()}
    return TrainResult(**fields)


def check_ranks(cfg: TrainConfig, world_size: int) -> None:
    """What a launcher checks before it starts `world_size` ranks: batch_pairs a multiple of it, and one
    GPU per rank when the ranks train on GPUs (ConfigError)."""
    check_world_size(cfg.batch_pairs, world_size)
    if wants_cuda(cfg.device) and torch.cuda.device_count() < world_size:
        raise ConfigError(f"world_size {world_size} but {torch.cuda.device_count()} GPU(s) visible (one per rank)")


def rank_arguments(
    points: str | Path,
    out_dir: str | Path,
    cfg: TrainConfig,
    flow_cfg: FlowConfig,
    result: str | Path,
    resume: bool = True,
) -> list[str]:
    """The arguments after `-m shapeflow_model.distributed` for a run of these configs that writes its
    result to `result` and prints its progress."""
    return [
        "--points",
        str(points),
        "--out-dir",
        str(out_dir),
        "--train",
        json.dumps(cfg.to_dict()),
        "--flow",
        json.dumps(flow_cfg.to_dict()),
        "--result",
        str(result),
        "--progress",
        *([] if resume else ["--no-resume"]),
    ]


def rank_progress(line: str) -> tuple[int, float, float | None] | None:
    """(step, loss, val) from one of rank 0's --progress lines; None for any other line."""
    if not line.startswith(PROGRESS):
        return None
    rec = json.loads(line[len(PROGRESS) :])
    return rec["step"], rec["loss"], rec["val"]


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
    args = _parser().parse_args(argv)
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


if __name__ == "__main__":
    sys.exit(main())
