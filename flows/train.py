"""Prefect flow `train`: the hub-and-spoke deformation space of a catalog, and its latent table.

Cached on content: the model is keyed by the configs and the preprocess keys of the shapes it was
trained on. When shapes are added or changed after training they are embedded into the existing space
(encoder-free: only their latents are optimised) instead of retraining, unless a retrain is asked for or
more than `retrain_share` of the catalog is new. Removed shapes leave the latent table. Training runs
in the flow's own process (one process per GPU; CUDA when present), resumable from its last checkpoint.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import numpy as np
from prefect import flow, task
from prefect.cache_policies import NO_CACHE
from tqdm import tqdm

from flows.common import content_key, current_model, file_sha256, now, preprocess_keys, ready_shapes
from pipeline import store
from pipeline.catalog import Catalog, load_catalog
from pipeline.errors import CatalogError, CheckpointError, StoreError
from shapeflow_model import FlowConfig, TrainConfig, embed_shapes, load_model, read_checkpoint, train_deformation_space

STAGE = "train"
TRAIN_OPTION_KEYS = {"preset", "flow", "train", "retrain_share", "embed_iterations"}


def train_settings(catalog: Catalog, preset: str | None = None, steps: int | None = None) -> dict[str, Any]:
    """Configs of the train stage from the catalog's `train:` section (preset, then overrides)."""
    options = catalog.options(STAGE)
    unknown = sorted(set(options) - TRAIN_OPTION_KEYS)
    if unknown:
        raise CatalogError(
            f"catalog {catalog.name!r}.train: unknown key(s) {unknown}; valid keys are {sorted(TRAIN_OPTION_KEYS)}"
        )
    preset = preset or options.get("preset", "light")
    train_cfg = TrainConfig.preset(preset, **dict(options.get("train", {}) or {}))
    if steps is not None:
        train_cfg = train_cfg.replace(steps=int(steps))
    flow_cfg = FlowConfig.preset(preset, **dict(options.get("flow", {}) or {}))
    retrain_share = float(options.get("retrain_share", 0.25))
    if not 0.0 <= retrain_share <= 1.0:
        raise CatalogError(f"catalog {catalog.name!r}.train.retrain_share must be in [0, 1]")
    return {
        "preset": preset,
        "train_cfg": train_cfg,
        "flow_cfg": flow_cfg,
        "retrain_share": retrain_share,
        "embed_iterations": int(options.get("embed_iterations", 30)),
    }


def load_surface_points(store_path: Path, shape_ids: list[str]) -> dict[str, np.ndarray]:
    return {
        sid: store.read_record(store_path, "shapes", sid, ["surface_points"])[0]["surface_points"] for sid in shape_ids
    }


def save_latent_table(path: Path, latents: dict[str, np.ndarray]) -> str:
    """Write {shape_id: latent} as .npz atomically; returns the file's sha256."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".tmp-{os.getpid()}-{path.name}")
    ids = sorted(latents)
    with open(tmp, "wb") as handle:
        vectors = np.stack([np.asarray(latents[sid], np.float32) for sid in ids])
        np.savez(handle, ids=np.array(ids), latents=vectors)
    os.replace(tmp, path)
    return file_sha256(path)


def load_latent_table(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as data:
        return {str(sid): vector for sid, vector in zip(data["ids"], data["latents"], strict=True)}


def latent_key(vector: np.ndarray) -> str:
    return content_key(np.asarray(vector, np.float32).tobytes().hex())


def checkpoint_usable(previous: dict[str, Any], config_key: str, steps: int) -> bool:
    """Whether the current model was trained with this config for this many steps and still loads."""
    checkpoint = Path(previous.get("checkpoint", ""))
    if previous.get("config_key") != config_key or previous.get("history", {}).get("steps") != steps:
        return False
    if not checkpoint.is_file() or file_sha256(checkpoint) != previous.get("checkpoint_sha"):
        return False
    try:
        read_checkpoint(checkpoint)
    except CheckpointError:
        return False
    return True


@task(name="train-deformation-space", cache_policy=NO_CACHE)
def train_task(
    catalog: Catalog,
    settings: dict[str, Any],
    shape_ids: list[str],
    run_dir: Path,
    show_progress: bool,
    resume: bool = True,
) -> dict[str, Any]:
    points = load_surface_points(catalog.store_path, shape_ids)
    train_cfg: TrainConfig = settings["train_cfg"]
    bar = tqdm(total=train_cfg.steps, desc=f"train {catalog.name}", unit="step", disable=not show_progress)
    last_val: list[float | None] = [None]

    def progress(step: int, loss: float, val_ratio: float | None) -> None:
        if val_ratio is not None:
            last_val[0] = val_ratio
        bar.n = step
        postfix = {"loss": f"{loss:.4g}"}
        if last_val[0] is not None:
            postfix["val/identity"] = f"{last_val[0]:.3f}"
        bar.set_postfix(postfix, refresh=False)
        bar.refresh()

    try:
        result = train_deformation_space(
            points, train_cfg, settings["flow_cfg"], run_dir, resume=resume, progress=progress
        )
    except CheckpointError as exc:
        raise CheckpointError(f"{exc}\n(cannot resume training: pass --retrain to start this run afresh)") from exc
    finally:
        bar.close()
    return {
        "checkpoint": str(result.best_checkpoint),
        "latents": result.latents,
        "train_ids": result.train_ids,
        "val_ids": result.val_ids,
        "best": result.best,
        "loss_history": result.loss_history,
        "val_history": result.val_history,
        "seconds": result.seconds,
        "steps": result.steps_done,
        "resumed_from": result.resumed_from,
    }


@task(name="embed-new-shapes", cache_policy=NO_CACHE)
def embed_task(
    catalog: Catalog,
    checkpoint: str,
    latents: dict[str, np.ndarray],
    reference_ids: list[str],
    new_ids: list[str],
    iterations: int,
) -> dict[str, np.ndarray]:
    import torch

    model, _, _ = load_model(checkpoint)
    references = load_surface_points(catalog.store_path, reference_ids)
    new_points = load_surface_points(catalog.store_path, new_ids)
    ref_latents = {sid: torch.as_tensor(latents[sid]) for sid in reference_ids}
    # Start each new latent at its nearest training shape's: 30 iterations from N(0, 1e-4) do not travel
    # far enough (held-out chairs: 0.59 vs 0.72 x the identity Chamfer, bench/results/train_quality.md).
    result = embed_shapes(model, ref_latents, references, new_points, iterations=iterations, score=False,
                          init="nearest")
    return {sid: vector.detach().cpu().numpy().astype(np.float32) for sid, vector in result.latents.items()}


@flow(name="train")
def train_flow(
    catalog_name: str,
    catalog_file: str = "data_catalog.yaml",
    preset: str | None = None,
    steps: int | None = None,
    retrain: bool = False,
    show_progress: bool = True,
) -> dict[str, Any]:
    """Train (or reuse, or extend by embedding) the catalog's deformation space. Returns a summary."""
    started = time.perf_counter()
    catalog = load_catalog(catalog_file, catalog_name)
    settings = train_settings(catalog, preset, steps)
    ready = ready_shapes(catalog)
    if len(ready) < 2:
        raise StoreError(f"catalog {catalog.name!r}: training needs at least 2 preprocessed shapes, {len(ready)} ready")
    pkeys = preprocess_keys(catalog)
    config_key = content_key(settings["train_cfg"].identity_dict(), settings["flow_cfg"].to_dict())
    try:
        previous = current_model(catalog)
    except StoreError:
        previous = {}
    known = previous.get("shapes", {})
    changed = [sid for sid in ready if known.get(sid, {}).get("preprocess_key") != pkeys[sid]]
    removed = sorted(set(known) - set(ready))
    reusable = (
        previous
        and previous.get("config_key") == config_key
        and Path(previous["checkpoint"]).is_file()
        and file_sha256(Path(previous["checkpoint"])) == previous.get("checkpoint_sha")
    )
    share_new = len(changed) / len(ready)
    must_train = retrain or not reusable or share_new > settings["retrain_share"]

    summary: dict[str, Any] = {
        "catalog": catalog.name,
        "shapes": len(ready),
        "changed": changed,
        "removed": removed,
        "trained": False,
        "embedded": [],
    }
    if not must_train and not changed and not removed:
        summary.update(
            checkpoint=previous["checkpoint"],
            seconds=time.perf_counter() - started,
            note="up to date: nothing to do",
        )
        return summary

    if must_train:
        data_key = content_key(config_key, sorted((sid, pkeys[sid]) for sid in ready))
        run_dir = catalog.paths["models"] / f"run-{data_key[:16]}"
        trained = train_task(catalog, settings, ready, run_dir, show_progress, resume=not retrain)
        checkpoint = trained["checkpoint"]
        latents = {sid: np.asarray(v, np.float32) for sid, v in trained["latents"].items()}
        origins = {sid: ("train" if sid in trained["train_ids"] else "validation") for sid in latents}
        history = {
            key: trained[key]
            for key in (
                "loss_history",
                "val_history",
                "best",
                "train_ids",
                "val_ids",
                "seconds",
                "steps",
                "resumed_from",
            )
        }
        summary.update(
            trained=True,
            best=trained["best"],
            train_seconds=trained["seconds"],
            steps=trained["steps"],
            reason="retrain requested"
            if retrain
            else (
                "no reusable model for this config and step count"
                if not reusable
                else f"{share_new:.0%} of the catalog is new"
            ),
        )
    else:
        checkpoint = previous["checkpoint"]
        latents = {
            sid: v
            for sid, v in load_latent_table(Path(previous["latent_table"])).items()
            if sid in ready and sid not in changed
        }
        origins = {sid: known[sid]["origin"] for sid in latents}
        history = previous.get("history", {})
        if changed:
            references = [sid for sid in latents if origins[sid] == "train"] or sorted(latents)
            new = embed_task(catalog, checkpoint, latents, references, changed, settings["embed_iterations"])
            latents.update(new)
            origins.update({sid: "embedded" for sid in new})
            summary["embedded"] = sorted(new)

    table_path = catalog.paths["models"] / f"latents-{content_key(sorted(latents), checkpoint)[:16]}.npz"
    table_sha = save_latent_table(table_path, latents)
    manifest = {
        "checkpoint": str(checkpoint),
        "checkpoint_sha": file_sha256(Path(checkpoint)),
        "config_key": config_key,
        "preset": settings["preset"],
        "latent_table": str(table_path),
        "latent_table_sha": table_sha,
        "shapes": {
            sid: {
                "preprocess_key": pkeys[sid],
                "origin": origins[sid],
                "latent_key": latent_key(latents[sid]),
            }
            for sid in sorted(latents)
        },
        "history": history,
        "last_run": now(),
    }
    store.write_manifest(catalog.store_path, STAGE, manifest)
    summary.update(checkpoint=str(checkpoint), latent_table=str(table_path), seconds=time.perf_counter() - started)
    return summary
