"""ShapeFlow's learning code, a standalone torch library: the flow deformer, hub-and-spoke training,
embedding, reconstruction and pose interpolation (torch + torchdiffeq; nothing from pipeline/ or flows/).

The public surface is the names below, imported on first use (PEP 562) so that importing the error
classes or the numpy helpers does not load torch:

    FlowConfig, TrainConfig, ConfigError          configs with presets "light" / "paper"
    Deformer, deform_points, deform_many          the deformer and chunked / batched inference
    train_deformation_space, TrainResult          training (checkpoints, resume, held-out validation)
    load_model, read_checkpoint, ModelInfo        a trained model + latent table from a checkpoint
    embed_shapes, EmbedResult                     encoder-free embedding of new point clouds
    chamfer, edge_length_loss, mesh_edges         losses
    choose_templates, nearest_in_latent,          latent-table queries
    nearest_to_latent
    enclosed_volume                               mesh volume (numpy)
    ShapeFlowError, CheckpointError, TrainingError
    reconstruction, pose                          submodules: reconstruction and pose interpolation
    distributed                                   data-parallel training (torchrun entry, `launch`)
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

_EXPORTS: dict[str, str] = {
    "CheckpointError": "errors",
    "ConfigError": "errors",
    "ShapeFlowError": "errors",
    "TrainingError": "errors",
    "FlowConfig": "config",
    "TrainConfig": "config",
    "Deformer": "deformer",
    "deform_points": "deformer",
    "default_device": "deformer",
    "deform_many": "inference",
    "train_deformation_space": "training",
    "TrainResult": "training",
    "split_shapes": "training",
    "load_model": "checkpoint",
    "read_checkpoint": "checkpoint",
    "ModelInfo": "checkpoint",
    "embed_shapes": "embedding",
    "EmbedResult": "embedding",
    "chamfer": "losses",
    "edge_length_loss": "losses",
    "mesh_edges": "losses",
    "choose_templates": "latents",
    "nearest_in_latent": "latents",
    "nearest_to_latent": "latents",
    "enclosed_volume": "geometry",
}

__all__ = [
    "CheckpointError",
    "ConfigError",
    "Deformer",
    "EmbedResult",
    "FlowConfig",
    "ModelInfo",
    "ShapeFlowError",
    "TrainConfig",
    "TrainResult",
    "TrainingError",
    "chamfer",
    "choose_templates",
    "default_device",
    "deform_many",
    "deform_points",
    "edge_length_loss",
    "embed_shapes",
    "enclosed_volume",
    "load_model",
    "mesh_edges",
    "nearest_in_latent",
    "nearest_to_latent",
    "read_checkpoint",
    "split_shapes",
    "train_deformation_space",
]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))


if TYPE_CHECKING:  # static analysers and IDEs see ordinary imports
    from .checkpoint import ModelInfo, load_model, read_checkpoint
    from .config import FlowConfig, TrainConfig
    from .deformer import Deformer, default_device, deform_points
    from .embedding import EmbedResult, embed_shapes
    from .errors import CheckpointError, ConfigError, ShapeFlowError, TrainingError
    from .geometry import enclosed_volume
    from .inference import deform_many
    from .latents import choose_templates, nearest_in_latent, nearest_to_latent
    from .losses import chamfer, edge_length_loss, mesh_edges
    from .training import TrainResult, split_shapes, train_deformation_space
