"""Prefect flow `train`: the catalog's deformation space (trained, reused, or extended by embedding).

The stage is `pipeline.stages.train` (the decision, the training and embedding calls, the manifest). Here
the work runs in the flow's own process (CUDA when present; `world_size` > 1: that many torchrun ranks) or,
asking for `gpus` on a cluster of the user's, as a Dask task on a worker with those resources; resumable
from its last checkpoint, with a progress bar, progress lines in the run log and a progress artifact.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger, task
from prefect.cache_policies import NO_CACHE
from tqdm import tqdm

from flows import observe
from flows.cluster import placed
from flows.registry import load_catalog
from pipeline.catalog import Catalog
from pipeline.errors import StoreError
from pipeline.files import content_key
from pipeline.records import ModelManifest, preprocessed
from pipeline.stages import train
from pipeline.stages.train import TrainRun
from shapeflow_model import fused


def prepare(catalog: Catalog, options: dict[str, Any]) -> dict[str, Any]:
    """The flow's parameters: the run's configs resolved once (an unknown preset, a bad step count or world
    size refused here, before any server starts) in place of --preset, --steps, --world-size and --gpus."""
    given = {k: options.get(k) for k in ("preset", "steps", "world_size", "gpus")}
    rest = {k: v for k, v in options.items() if k not in given}
    return rest | {"configs": catalog.config("train").resolve(**given)}


@task(name="train-deformation-space", cache_policy=NO_CACHE)
def train_task(
    catalog: Catalog,
    train_cfg,
    flow_cfg,
    shape_ids: list[str],
    key: str,
    resume: bool,
    show: bool,
    world_size: int = 1,
    lines_on: bool = True,
):
    """Train the space (`show`: a bar; `lines_on`: progress lines on stderr, `observe.Progress`)."""
    bar = tqdm(total=train_cfg.steps, desc=f"train {catalog.name}", unit="step", disable=None if show else True)
    last_val: list[float | None] = [None]
    logger = get_run_logger()
    lines: list[observe.Progress] = []  # made at the first step: a resumed run's rate counts from its own start

    with observe.progress("training", catalog.name, train_cfg.steps) as artifact:

        def progress(step: int, loss: float, val_ratio: float | None) -> None:
            last_val[0] = val_ratio if val_ratio is not None else last_val[0]
            bar.n = step
            postfix = {"loss": f"{loss:.4g}"} | ({"val/identity": f"{last_val[0]:.3f}"} if last_val[0] else {})
            bar.set_postfix(postfix, refresh=False)
            bar.refresh()
            note = f"step {step}/{train_cfg.steps}, " + ", ".join(f"{k} {v}" for k, v in postfix.items())
            artifact(step, note)
            if not lines:
                lines.append(observe.Progress(catalog.name, "train", train_cfg.steps, "step", lines_on, step - 1))
            (lines[0].end if step == train_cfg.steps else lines[0].update)(step, note)

        points, meshes = train.load_training_inputs(catalog.store_path, shape_ids, train_cfg.edge_loss_weight > 0)
        out = catalog.layout.model_run(key)
        try:
            return train.train_space(points, train_cfg, flow_cfg, out, resume, progress, meshes, world_size)
        finally:
            bar.close()
            for line in fused.choices_made():  # which path the legs ran on, and why: once per run
                logger.info(f"train {catalog.name}: {line}")


@task(name="embed-new-shapes", cache_policy=NO_CACHE)
def embed_task(catalog: Catalog, model: ModelManifest, latents: dict, refs: list[str], new: list[str], iterations: int):
    store_path = catalog.store_path
    references, new_points = train.load_surface_points(store_path, refs), train.load_surface_points(store_path, new)
    return train.embed_new(model.checkpoint, latents, references, new_points, iterations)


@flow(name="train")
def train_flow(
    catalog_name: str,
    catalog_file: str = "data_catalog.yaml",
    configs: TrainRun | None = None,
    retrain: bool = False,
    show_progress: bool = True,
    preset: str | None = None,
    steps: int | None = None,
    world_size: int | None = None,
    gpus: int | None = None,
) -> dict[str, Any]:
    """Train (or reuse, or extend by embedding) the catalog's deformation space with `configs` (resolved by
    `prepare`; None: resolved here from the catalog and `preset`, `steps`, `world_size`, `gpus`). Returns
    a summary."""
    started = time.perf_counter()
    catalog = load_catalog(catalog_file, catalog_name)
    settings: train.TrainSettings = catalog.config("train")
    configs = configs or settings.resolve(preset, steps, world_size, gpus)
    train_cfg, flow_cfg, world_size, gpus = configs.train, configs.flow, configs.world_size, configs.gpus
    shapes = preprocessed(catalog.store_path, catalog.name)
    if len(shapes.ready) < 2:
        raise StoreError(f"catalog {catalog.name!r}: training needs at least 2 preprocessed shapes")
    key = train.config_key(train_cfg, flow_cfg)
    previous = ModelManifest.read(catalog.store_path)
    ready, pkeys = list(shapes.ready), shapes.keys
    state = train.model_state(previous, key, train_cfg.steps)
    plan = train.plan_training(ready, pkeys, previous, state, retrain, settings.retrain_share)
    summary: dict[str, Any] = {
        "catalog": catalog.name,
        "shapes": len(ready),
        "changed": plan.changed,
        "removed": plan.removed,
        "trained": False,
        "embedded": [],
    }
    if plan.action == "none":
        summary |= {
            "checkpoint": previous.checkpoint,
            "note": plan.reason,
            "did_work": False,
            "seconds": time.perf_counter() - started,
        }
        return observe.publish("train", summary, describe)
    if plan.action == "train":
        data_key = content_key(key, sorted((sid, pkeys[sid]) for sid in ready))
        run = placed(train_task, {"GPU": gpus} if gpus else None)  # on a GPU worker of the user's cluster
        show = show_progress and run is train_task  # no bar in a Dask worker's log
        lines_on = observe.lines_wanted(show)
        result = run(catalog, train_cfg, flow_cfg, ready, data_key, plan.resume, show, world_size, lines_on)
        checkpoint = str(result.best_checkpoint)
        latents = dict(result.latents)
        origins = {sid: "train" if sid in result.train_ids else "validation" for sid in latents}
        history = train.trained_history(result, train_cfg.steps)
        summary.update(
            trained=True,
            best=result.best,
            train_seconds=result.seconds,
            steps=result.steps_done,
            reason=plan.reason,
            trained_on=len(result.train_ids),
            held_out=len(result.val_ids),
            world_size=result.extra.get("world_size", 1),
            gpus=gpus,
        )
    else:
        checkpoint, history = previous.checkpoint, previous.history
        latents = {sid: v for sid, v in previous.latents().items() if sid in ready and sid not in plan.changed}
        origins = {sid: previous.shapes[sid].origin for sid in latents}
        if plan.changed:
            refs = [sid for sid in latents if origins[sid] == "train"] or sorted(latents)
            new = embed_task(catalog, previous, latents, refs, plan.changed, settings.embed_iterations)
            latents.update(new)
            origins.update({sid: "embedded" for sid in new})
            summary["embedded"] = sorted(new)
    model = train.record_model(catalog.layout, checkpoint, latents, origins, pkeys, key, configs.preset, history)
    observe.materialize(
        Path(model.checkpoint).parent,
        f"model {catalog.name}",
        "the deformation space",
        [catalog.store_path / "shapes"],
        {"shapes": len(latents), "best": history.get("best")},
    )
    summary |= {
        "checkpoint": model.checkpoint,
        "latent_table": model.latent_table,
        "did_work": True,
        "seconds": time.perf_counter() - started,
    }
    return observe.publish("train", summary, describe)


def describe(summary: dict[str, Any]) -> str:
    name = summary["catalog"]
    if summary.get("note"):
        return f"train {name}: {summary['note']} ({summary['shapes']} shapes)\n  checkpoint: {summary['checkpoint']}"
    if summary["trained"]:
        lines = [
            f"train {name}: trained on {summary['trained_on']} shapes, {summary['held_out']} held out for "
            f"validation ({summary['reason']}), {summary['steps']} steps in {summary['train_seconds']:.0f} s"
        ]
        if summary["held_out"]:
            lines.append(
                f"  the {summary['held_out']} held-out shapes are embedded (their latents fitted at the best "
                "checkpoint): canonicalised, mapped and retrievable like the others"
            )
        best = summary.get("best") or {}
        if best:
            lines.append(
                f"  best held-out Chamfer {best.get('chamfer'):.5f} = {best.get('ratio'):.3f} x the "
                f"identity map's, at step {best.get('step')}"
            )
    else:
        lines = [
            f"train {name}: model reused; {len(summary['embedded'])} new or changed shape(s) embedded, "
            f"{len(summary['removed'])} removed"
        ]
    return "\n".join([*lines, f"  checkpoint: {summary['checkpoint']}"])
