"""Stage `train`: a catalog's hub-and-spoke deformation space and its latent table.

The model is keyed by its configs and the preprocess keys of the shapes it was trained on. When shapes
are added or changed after training they are embedded into the existing space (encoder-free: only their
latents are optimised) instead of retraining, unless a retrain is asked for, no reusable model exists, or
more than `retrain_share` of the catalog is new; removed shapes leave the latent table. A model is
reusable when it was trained with the same configs to the same step count and its files are the ones
recorded (sha256): a higher step count continues training from the run's last checkpoint, a damaged
checkpoint is trained anew (`model_state`). `plan_training` decides (pure), `train_space` and `embed_new`
do the work (shapeflow_model), `record_model` writes the latent table and the manifest that every later
stage reads.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from pipeline import store
from pipeline.errors import CheckpointError, ConfigError
from pipeline.files import content_key, file_sha256
from pipeline.layout import CatalogLayout
from pipeline.records import ModelManifest, ShapeInfo, latent_key, save_latent_table
from pipeline.stages.base import now
from shapeflow_model import FlowConfig, TrainConfig, check_world_size

if TYPE_CHECKING:
    from shapeflow_model import TrainResult

STAGE = "train"


@dataclass(frozen=True)
class TrainSettings:
    """The catalog's `train:` section: a model preset and overrides of its configs."""

    preset: str = "light"
    """Model preset: light (the CPU default) or paper (the paper's sizes, for a GPU)."""
    flow: dict[str, Any] = field(default_factory=dict)
    """FlowConfig overrides of the preset (shapeflow_model.FlowConfig)."""
    train: dict[str, Any] = field(default_factory=dict)
    """TrainConfig overrides of the preset."""
    retrain_share: float = 0.25
    """Retrain instead of embedding when more than this share of the catalog is new or changed."""
    embed_iterations: int = 30
    """Adam steps that embed each new shape into an existing space."""
    world_size: int | None = None
    """Data-parallel training processes (torch.distributed ranks; one GPU each, nccl, when CUDA is there, else
    gloo on the CPU); default `gpus`, or 1: one process, as without it. Each global batch (batch_pairs) is
    split between the ranks, so it must be a multiple of world_size; what is trained does not change (the
    model's key ignores it: a run may resume with another world size)."""
    gpus: int = 0
    """GPUs the train task asks a Dask cluster for: on a cluster of the user's (--dask-address) it runs as a
    Dask task with resources={"GPU": gpus}, so on a worker started with `dask worker --resources GPU=n`,
    n >= gpus; 0, or no --dask-address (a LocalCluster): in the command's own process, as ever."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.retrain_share <= 1.0:
            raise ConfigError(f"retrain_share must be in [0, 1], got {self.retrain_share}")
        if self.embed_iterations < 1:
            raise ConfigError(f"embed_iterations must be >= 1, got {self.embed_iterations}")
        # An unknown preset or override key, or a world size that does not divide the batch, is refused now,
        # not after preprocessing.
        self.parallel(self.configs()[0])

    def resolve(
        self,
        preset: str | None = None,
        steps: int | None = None,
        world_size: int | None = None,
        gpus: int | None = None,
    ) -> TrainRun:
        """The run's configs, resolved once from the section and the command's options (checked here: an
        unknown preset, a bad step count or world size is a ConfigError); the flow receives the result."""
        train_cfg, flow_cfg = self.configs(preset, steps)
        world, gpus = self.parallel(train_cfg, world_size, gpus)
        return TrainRun(preset or self.preset, train_cfg, flow_cfg, world, gpus)

    def configs(self, preset: str | None = None, steps: int | None = None) -> tuple[TrainConfig, FlowConfig]:
        """(TrainConfig, FlowConfig) of `preset` (default: the section's) with the section's overrides."""
        preset = preset or self.preset
        train_cfg = TrainConfig.preset(preset, **self.train)
        if steps is not None:
            train_cfg = train_cfg.replace(steps=int(steps))
        return train_cfg, FlowConfig.preset(preset, **self.flow)

    def parallel(
        self, train_cfg: TrainConfig, world_size: int | None = None, gpus: int | None = None
    ) -> tuple[int, int]:
        """(world_size, gpus) of a run: the command line's where given, else the section's (see the fields)."""
        gpus = self.gpus if gpus is None else gpus
        world = world_size if world_size is not None else self.world_size
        world = max(1, gpus) if world is None else world
        if gpus < 0:
            raise ConfigError(f"gpus must be >= 0, got {gpus}")
        if gpus and world > gpus:
            raise ConfigError(f"world_size {world} is more than gpus {gpus}: each rank trains on a GPU of its own")
        check_world_size(train_cfg.batch_pairs, world)
        return world, gpus


@dataclass(frozen=True)
class TrainRun:
    """A train run's configs as `TrainSettings.resolve` made them: the preset's, with the catalog section's
    overrides and the command's (--preset, --steps, --world-size, --gpus) applied once."""

    preset: str
    train: TrainConfig
    flow: FlowConfig
    world_size: int = 1
    gpus: int = 0


def config_key(train_cfg: TrainConfig, flow_cfg: FlowConfig) -> str:
    return content_key(train_cfg.identity_dict(), flow_cfg.to_dict())


@dataclass(frozen=True)
class ModelState:
    """Whether the current model can be reused as it is; if not, why, and whether training may resume."""

    reusable: bool
    reason: str = ""
    resume: bool = True  # a training run continues from its folder's last checkpoint (same configs)


def model_state(previous: ModelManifest | None, key: str, steps: int) -> ModelState:
    """The current model against these configs (`key`) and this step count (see the module doc)."""
    if previous is None or previous.config_key != key:
        return ModelState(False, "no model for this config yet")
    damage = previous.damage()
    if damage:
        return ModelState(False, f"{damage}: trained anew", resume=False)
    target = previous.history.get("steps_target", previous.history.get("steps"))
    if target != steps:
        if steps < previous.history.get("steps", 0):
            return ModelState(False, f"the step count changed ({target} -> {steps}): trained anew", resume=False)
        return ModelState(False, f"the step count changed ({target} -> {steps}): training continues")
    return ModelState(True)


@dataclass(frozen=True)
class TrainPlan:
    """What the stage does this run: "train", "embed" (new shapes into the existing space) or "none"."""

    action: str
    reason: str
    ready: list[str]
    changed: list[str]  # ready shapes the current model does not hold under their preprocess key
    removed: list[str]  # shapes the model holds that are no longer ready
    resume: bool = True  # "train" continues from the last checkpoint of its run folder


def plan_training(
    ready: list[str],
    preprocess_keys: dict[str, str],
    previous: ModelManifest | None,
    state: ModelState,
    retrain: bool,
    retrain_share: float,
) -> TrainPlan:
    known = previous.shapes if previous else {}
    changed = [sid for sid in ready if sid not in known or known[sid].preprocess_key != preprocess_keys[sid]]
    removed = sorted(set(known) - set(ready))
    share_new = len(changed) / len(ready) if ready else 0.0
    if retrain:
        return TrainPlan("train", "retrain requested", ready, changed, removed, resume=False)
    if not state.reusable:
        return TrainPlan("train", state.reason, ready, changed, removed, resume=state.resume)
    if share_new > retrain_share:
        return TrainPlan("train", f"{share_new:.0%} of the catalog is new", ready, changed, removed)
    if changed or removed:
        return TrainPlan("embed", "new or removed shapes", ready, changed, removed)
    return TrainPlan("none", "up to date: nothing to do", ready, changed, removed)


def load_training_inputs(
    store_path: Path, shape_ids: list[str], meshes: bool = False
) -> tuple[dict[str, np.ndarray], dict[str, tuple[np.ndarray, np.ndarray]] | None]:
    """({shape_id: surface points}, {shape_id: (vertices, faces)} of the simplified meshes, for the edge-length
    loss, or None unless `meshes`), each shape's record read once."""
    names = ["surface_points", "vertices", "faces"] if meshes else ["surface_points"]
    arrays = {sid: store.read_record(store_path, "shapes", sid, names)[0] for sid in shape_ids}
    points = {sid: a["surface_points"] for sid, a in arrays.items()}
    return points, ({sid: (a["vertices"], a["faces"]) for sid, a in arrays.items()} if meshes else None)


def load_surface_points(store_path: Path, shape_ids: list[str]) -> dict[str, np.ndarray]:
    return load_training_inputs(store_path, shape_ids)[0]


def train_space(
    points: dict[str, np.ndarray],
    train_cfg: TrainConfig,
    flow_cfg: FlowConfig,
    run_dir: Path,
    resume: bool = True,
    progress: Callable[[int, float, float | None], None] | None = None,
    meshes: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
    world_size: int = 1,
) -> TrainResult:
    """Train the deformation space of `points` ({shape_id: surface points (N, 3)}) in `run_dir`: in this
    process, or data-parallel over `world_size` processes on this machine (torchrun). `meshes` ({shape_id:
    (vertices, faces)}) for the edge-length loss (one process only)."""
    from pipeline.data_parallel import launch
    from shapeflow_model import train_deformation_space

    try:
        if world_size > 1:
            if meshes is not None:
                raise ConfigError("the edge-length loss trains in one process: set world_size 1 or edge_loss_weight 0")
            result = launch(points, train_cfg, flow_cfg, run_dir, world_size, resume=resume, progress=progress)
        else:
            result = train_deformation_space(
                points, train_cfg, flow_cfg, run_dir, resume=resume, progress=progress, meshes=meshes
            )
    except CheckpointError as exc:
        raise CheckpointError(f"{exc}\n(cannot resume training: pass --retrain to start this run afresh)") from exc
    return result


def embed_new(
    checkpoint: str,
    latents: dict[str, np.ndarray],
    references: dict[str, np.ndarray],
    new_points: dict[str, np.ndarray],
    iterations: int,
) -> dict[str, np.ndarray]:
    """Latents of `new_points` in the trained space, fitted against the `references` (training shapes)."""
    import torch

    from shapeflow_model import embed_shapes, load_model

    model, _, _ = load_model(checkpoint)
    ref_latents = {sid: torch.as_tensor(latents[sid]) for sid in references}
    # Start each new latent at its nearest training shape's: 30 iterations from N(0, 1e-4) do not travel
    # far enough (held-out chairs: 0.59 vs 0.72 x the identity Chamfer, measured in commit 295cf6d).
    result = embed_shapes(
        model, ref_latents, references, new_points, iterations=iterations, score=False, init="nearest"
    )
    return {sid: vector.detach().cpu().numpy().astype(np.float32) for sid, vector in result.latents.items()}


def trained_history(result: TrainResult, steps_target: int) -> dict[str, Any]:
    return {
        "steps_target": steps_target,  # the step count asked for (a time budget may stop it earlier)
        "loss_history": result.loss_history,
        "val_history": result.val_history,
        "best": result.best,
        "train_ids": result.train_ids,
        "val_ids": result.val_ids,
        "seconds": result.seconds,
        "steps": result.steps_done,
        "resumed_from": result.resumed_from,
    }


def record_model(
    layout: CatalogLayout,
    checkpoint: str,
    latents: dict[str, np.ndarray],
    origins: dict[str, str],
    preprocess_keys: dict[str, str],
    key: str,
    preset: str,
    history: dict[str, Any],
) -> ModelManifest:
    """Write the latent table and the model manifest (the contract of every later stage)."""
    latents = {sid: np.asarray(v, np.float32) for sid, v in latents.items()}
    # Named by the checkpoint's bytes, not its path: the same model trained again (or a data root moved) names
    # the same table, instead of leaving the first beside a copy of it.
    checkpoint_sha = file_sha256(checkpoint)
    table = layout.latent_table(content_key(sorted(latents), checkpoint_sha))
    table_sha = save_latent_table(table, latents)
    manifest = ModelManifest(
        ready=tuple(sorted(latents)),
        checkpoint=str(checkpoint),
        checkpoint_sha=checkpoint_sha,
        config_key=key,
        preset=preset,
        latent_table=str(table),
        latent_table_sha=table_sha,
        shapes={
            sid: ShapeInfo(preprocess_keys[sid], origins[sid], latent_key(latents[sid])) for sid in sorted(latents)
        },
        history=history,
        last_run=now(),
    )
    manifest.write(layout.store)
    return manifest
