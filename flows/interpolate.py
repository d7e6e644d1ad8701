"""Prefect flow `interpolate`: pose interpolation between key frames, and its volume curves.

The stage is `pipeline.stages.interpolate` (key frames, training one variant, the output files). Variants
run one after the other in the flow's process (torch uses all its threads). The output folder is
catalog-independent (default data/05_reports/pose); a catalog's `reports/pose` has its HTML report embed
the results.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
from prefect import flow, task
from prefect.cache_policies import NO_CACHE
from tqdm import tqdm

from pipeline.catalog import Catalog
from pipeline.errors import ConfigError
from pipeline.layout import PoseFiles
from pipeline.stages import interpolate
from pipeline.stages.interpolate import DEFAULT_OUT


def prepare(catalog: Catalog | None, options: dict[str, Any]) -> dict[str, Any]:
    """The flow's parameters: the output folder is the catalog's reports/pose when a catalog is named (its
    report shows it), else --out or the default; no mesh named: the built-in figure."""
    out = options.get("out_dir") or (str(catalog.layout.pose.folder) if catalog is not None else DEFAULT_OUT)
    return {**options, "meshes": options.get("meshes") or None, "out_dir": out}


@task(name="train-pose-variant", cache_policy=NO_CACHE)
def variant_task(
    frames: np.ndarray,
    faces: np.ndarray,
    variant: str,
    overrides: dict[str, Any],
    n_eval: int,
    steps: int,
    show_progress: bool,
) -> dict[str, Any]:
    """Train one variant, interpolate, summarise: {summary, blended frames, losses, config}."""
    bar = tqdm(total=steps, desc=f"pose {variant}", unit="step", disable=not show_progress)

    def progress(step: int, loss: float) -> None:
        bar.n = step
        bar.set_postfix(loss=f"{loss:.4g}", refresh=False)
        bar.refresh()

    try:
        return interpolate.train_variant(frames, faces, variant, overrides, n_eval, progress)
    finally:
        bar.close()


@flow(name="interpolate")
def interpolate_flow(
    meshes: list[str] | None = None,
    out_dir: str = DEFAULT_OUT,
    variants: list[str] | None = None,
    steps: int | None = None,
    vertices_per_step: int | None = None,
    edges_per_step: int | None = None,
    max_seconds: float | None = None,
    frames_per_segment: int = 21,
    n_faces: int = 4000,
    show_progress: bool = True,
) -> dict[str, Any]:
    """Train the pose flows, write frames, the volume plot and table. Returns a summary."""
    import torch

    from shapeflow_model import POSE_VARIANTS, PoseConfig

    started = time.perf_counter()
    variants = list(variants) if variants else list(POSE_VARIANTS)
    unknown = sorted(set(variants) - set(POSE_VARIANTS))
    if unknown:
        raise ConfigError(f"interpolate: unknown variant(s) {unknown}; valid are {list(POSE_VARIANTS)}")
    if frames_per_segment < 2:
        raise ConfigError(f"interpolate: frames_per_segment must be >= 2, got {frames_per_segment}")
    frames, faces, described = interpolate.key_frames(meshes, n_faces)
    out = PoseFiles(Path(out_dir))
    overrides = {
        "steps": steps,
        "vertices_per_step": vertices_per_step,
        "edges_per_step": edges_per_step,
        "max_seconds": max_seconds,
    }
    overrides = interpolate.training_overrides(overrides, torch.cuda.is_available())
    rows, files = interpolate.linear_rows(out, frames, faces, frames_per_segment)
    history: dict[str, Any] = {}
    for variant in variants:
        total = PoseConfig.preset(variant, **overrides).steps
        res = variant_task(frames, faces, variant, overrides, frames_per_segment, total, show_progress)
        rows[variant] = res["summary"]
        files[variant] = interpolate.write_frames(out.frames(variant), res["blended"], faces)
        history[variant] = {k: res[k] for k in ("losses", "fit_losses", "edge_losses", "config")}
    table = interpolate.write_outputs(out, described, frames_per_segment, rows, files, history, variants)
    keys = ("min", "max", "one_sided_min", "one_sided_max", "seconds")
    return {
        "folder": str(out.folder),
        "key_frames": described,
        "table": table,
        "headline": interpolate.headline(rows),
        "training": overrides,
        "methods": {m: {k: r.get(k) for k in keys} for m, r in rows.items()},
        "plot": str(out.plot),
        "seconds": time.perf_counter() - started,
    }


def describe(summary: dict[str, Any]) -> str:
    given = "".join(f", {k} {v}" for k, v in summary.get("training", {}).items())
    return "\n".join(
        [
            f"interpolate: {summary['key_frames']} ({summary['seconds']:.0f} s{given})",
            *(f"  {line}" for line in summary.get("headline", [])),
            summary["table"],
            f"  frames, plot and table: {summary['folder']}",
        ]
    )
