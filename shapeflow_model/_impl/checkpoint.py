"""Checkpoint files: one torch file per checkpoint, written atomically, read with weights_only=True.

Contents (all plain types and tensors, so `torch.load(weights_only=True)` reads them):
    format, torch_version, step,
    flow_config / train_config: JSON strings of the configs,
    model: the Deformer's state_dict,
    train_ids: list[str], latents: (n_train, c) tensor (rows in train_ids order),
    val_ids: list[str], val_latents: (n_val, c) tensor or None (fitted with the network frozen),
    optimizer: Adam state_dict, rng: sampling generator state (uint8 tensor),
    loss_history: list[float] (one per step), val_history: list[dict], best: dict or None.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from .config import ConfigError, FlowConfig, TrainConfig
from .deformer import Deformer, resolve_device
from .errors import CheckpointError

FORMAT = "shapeflow-checkpoint-v1"
REQUIRED = (
    "format",
    "step",
    "flow_config",
    "train_config",
    "model",
    "train_ids",
    "latents",
    "val_ids",
    "val_latents",
    "optimizer",
    "rng",
    "loss_history",
    "val_history",
    "best",
)


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> Path:
    """Write `payload` to `path` atomically (temp file in the same folder, fsync, rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = {"format": FORMAT, "torch_version": str(torch.__version__), **payload}
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o644)  # mkstemp creates 0600: a checkpoint is an output others read
        with os.fdopen(fd, "wb") as fh:
            torch.save(data, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load and validate a checkpoint's dict (on CPU). Any defect raises CheckpointError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint file not found")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for truncated / foreign files
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(exc).__name__}: {exc})") from exc
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        got = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise CheckpointError(f"{path}: not a ShapeFlow checkpoint (format {got!r}, expected {FORMAT!r})")
    missing = [k for k in REQUIRED if k not in data]
    if missing:
        raise CheckpointError(f"{path}: incomplete checkpoint, missing {missing}")
    try:
        data["flow_cfg"] = FlowConfig.from_dict(json.loads(data["flow_config"]))
        data["train_cfg"] = TrainConfig.from_dict(json.loads(data["train_config"]))
    except (ConfigError, ValueError, TypeError) as exc:
        raise CheckpointError(f"{path}: invalid configuration in checkpoint ({exc})") from exc
    lat = data["latents"]
    c = data["flow_cfg"].latent_size
    if not isinstance(lat, Tensor) or lat.dim() != 2 or lat.shape != (len(data["train_ids"]), c):
        raise CheckpointError(
            f"{path}: latent table shape {getattr(lat, 'shape', None)} does not match "
            f"{len(data['train_ids'])} training shapes x latent size {c}"
        )
    vl = data["val_latents"]
    if vl is not None and (not isinstance(vl, Tensor) or vl.shape != (len(data["val_ids"]), c)):
        raise CheckpointError(f"{path}: held-out latent table does not match {len(data['val_ids'])} shapes x {c}")
    return data


def build_deformer(
    flow_cfg: FlowConfig, state: dict[str, Tensor], path: str | Path, device: torch.device | None = None
) -> Deformer:
    """A fresh Deformer with `state` loaded, after checking every key and shape (never a partial load)."""
    model = Deformer(flow_cfg)
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    wrong = sorted(
        k
        for k in set(expected) & set(state)
        if not isinstance(state[k], Tensor) or tuple(state[k].shape) != tuple(expected[k].shape)
    )
    if missing or unexpected or wrong:
        raise CheckpointError(
            f"{path}: network weights do not match the configuration "
            f"(missing {missing[:5]}, unexpected {unexpected[:5]}, wrong shape {wrong[:5]})"
        )
    model.load_state_dict(state, strict=True)
    return model.to(device) if device is not None else model


@dataclass
class ModelInfo:
    """What a checkpoint says about its model, besides the weights."""

    path: Path
    flow: FlowConfig
    train: TrainConfig
    step: int
    train_ids: list[str]
    val_ids: list[str]
    best: dict[str, Any] | None = None
    val_history: list[dict[str, Any]] = field(default_factory=list)


def load_model(
    checkpoint_path: str | Path, device: str | torch.device | None = "auto"
) -> tuple[Deformer, dict[str, Tensor], ModelInfo]:
    """Load a trained deformer for inference.

    Returns (deformer in eval mode on `device`, latents {shape_id: (c,) tensor on that device} for the
    training shapes and the held-out shapes (fitted with the network frozen), ModelInfo).
    """
    data = read_checkpoint(checkpoint_path)
    dev = resolve_device(device)
    model = build_deformer(data["flow_cfg"], data["model"], checkpoint_path, dev).eval()
    latents = {sid: data["latents"][k].to(dev) for k, sid in enumerate(data["train_ids"])}
    if data["val_latents"] is not None:
        latents.update({sid: data["val_latents"][k].to(dev) for k, sid in enumerate(data["val_ids"])})
    info = ModelInfo(
        Path(checkpoint_path),
        data["flow_cfg"],
        data["train_cfg"],
        int(data["step"]),
        list(data["train_ids"]),
        list(data["val_ids"]),
        data["best"],
        list(data["val_history"]),
    )
    return model, latents, info
