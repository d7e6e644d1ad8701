"""ShapeFlow's learning code, a standalone torch library: the flow deformer, hub-and-spoke training,
embedding, reconstruction and pose interpolation (torch + torchdiffeq; nothing from pipeline/ or flows/).

The public surface is `PUBLIC` below, listed once: every name in it is `shapeflow_model.<name>`, imported
from its module on first use (PEP 562), so that importing the error classes or the numpy helpers does not
load torch (about 4 s). `MODULES` are public as modules: `python -m shapeflow_model.distributed` is the
torchrun entry of data-parallel training, `shapeflow_model.fused` (the engine itself is `_impl/fused.py`)
the CPU engine's control (`prepare`, `forced`, `active_target`, `describe`). Everything else
(`shapeflow_model._impl`) is internal.
"""

from __future__ import annotations

import importlib
from typing import Any

#: {module: its public names}, the one list of the library's surface.
PUBLIC: dict[str, tuple[str, ...]] = {
    "_impl.errors": ("ShapeFlowError", "ConfigError", "CheckpointError", "TrainingError"),
    # configs with presets "light" / "paper"
    "_impl.config": ("FlowConfig", "TrainConfig", "EmbedConfig", "check_world_size", "load_config", "config_dict"),
    # the deformer and chunked / batched inference
    "_impl.deformer": ("Deformer", "deform_points"),
    "_impl.inference": ("deform_many",),
    # training (checkpoints, resume, held-out validation); a trained model + latent table from a checkpoint
    "_impl.training": ("train_deformation_space", "TrainResult"),
    "_impl.checkpoint": ("load_model", "read_checkpoint", "ModelInfo"),
    # encoder-free embedding of new point clouds
    "_impl.embedding": ("embed_shapes", "EmbedResult"),
    "_impl.losses": ("chamfer", "edge_length_loss", "mesh_edges"),
    # latent-table queries
    "_impl.latents": ("choose_templates", "nearest_in_latent", "nearest_to_latent"),
    "_impl.geometry": ("enclosed_volume",),
    # reconstruction by retrieval and deformation
    "_impl.reconstruction": (
        "ReconstructConfig",
        "Template",
        "Reconstruction",
        "reconstruct",
        "embed_observations",
        "nearest_by_chamfer",
        "noisy_observation",
    ),
    # pose interpolation between key frames
    "_impl.pose": (
        "PoseConfig",
        "PoseResult",
        "PoseSequence",
        "POSE_VARIANTS",
        "PAPER_VOLUME_RATIO",
        "train_pose_flow",
        "interpolate",
        "linear_interpolation",
        "summarise_sequence",
        "volume_table",
    ),
    # data-parallel training's torchrun entry (`python -m shapeflow_model.distributed`): its points file, and
    # what a launcher of its ranks needs (its checks, their arguments, rank 0's progress lines and result)
    "distributed": ("save_points", "load_points", "check_ranks", "rank_arguments", "rank_progress", "read_result"),
}

#: The modules that are public as modules (see above): {public name: the module}.
MODULES = {"distributed": "distributed", "fused": "_impl.fused"}

_MODULE_OF = {name: module for module, names in PUBLIC.items() for name in names}
__all__ = sorted(_MODULE_OF)


def __getattr__(name: str) -> Any:
    if name in MODULES:
        module = importlib.import_module(f".{MODULES[name]}", __name__)
        globals()[name] = module
        return module
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__) | set(MODULES))
