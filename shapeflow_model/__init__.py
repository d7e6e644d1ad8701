"""ShapeFlow learning code: the flow deformer, hub-and-spoke training, embedding (torch + torchdiffeq).

Public API (see each module for details):
    FlowConfig, TrainConfig                     configs with presets "light" / "paper"
    Deformer, deform_points, default_device     the deformer and chunked inference
    train_deformation_space, TrainResult        training (checkpoints, resume, validation)
    load_model, ModelInfo                       trained model + latent table from a checkpoint
    embed_shapes, EmbedResult                   encoder-free embedding of new point clouds
    chamfer, edge_length_loss, mesh_edges       losses
"""

from .checkpoint import ModelInfo, load_model
from .config import ConfigError, FlowConfig, TrainConfig
from .deformer import Deformer, default_device, deform_points
from .embedding import EmbedResult, embed_shapes
from .losses import chamfer, edge_length_loss, mesh_edges
from .training import TrainResult, split_shapes, train_deformation_space

__all__ = [
    "ConfigError",
    "Deformer",
    "EmbedResult",
    "FlowConfig",
    "ModelInfo",
    "TrainConfig",
    "TrainResult",
    "chamfer",
    "default_device",
    "deform_points",
    "edge_length_loss",
    "embed_shapes",
    "load_model",
    "mesh_edges",
    "split_shapes",
    "train_deformation_space",
]
