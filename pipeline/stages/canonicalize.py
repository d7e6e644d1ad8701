"""Stage `canonicalize`: every shape deformed to the hub (surface samples, mesh vertices, and the vertices of
the input mesh at full resolution when preprocessing kept it).

`canonicalize_shapes(model, shapes, latents)` is the pure function: many shapes per solve (batched), and
for each the round-trip error |Phi_0i(Phi_i0(x)) - x| of its samples, the integrator's quality figure
(docs/MODEL.md). A record is keyed by the shape's preprocess key, its latent and the checkpoint: a new
checkpoint or a re-embedded shape recomputes, an unchanged one does nothing.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import store
from pipeline.catalog import Catalog
from pipeline.files import content_key
from pipeline.records import CanonicalManifest, ModelManifest, load_latent_table
from pipeline.stages.base import Item, ItemStage, StageRun, now

STAGE = "canonicalize"
ROUND_TRIP_POINTS = 1024


@dataclass(frozen=True)
class ShapeSamples:
    """What canonicalisation reads of a shape: its surface samples and mesh vertices (normalised frame)."""

    surface_points: np.ndarray  # (N, 3)
    vertices: np.ndarray  # (V, 3)
    original_vertices: np.ndarray | None = None  # (V0, 3) the input mesh's vertices, when kept


@dataclass(frozen=True)
class Canonical:
    """A shape at the hub: canonical coordinates of its samples and vertices, and the round-trip error."""

    surface_canonical: np.ndarray  # (N, 3)
    vertices_canonical: np.ndarray  # (V, 3)
    round_trip_mean: float
    round_trip_max: float
    original_canonical: np.ndarray | None = None  # (V0, 3)


def canonicalize_shapes(
    model: Any, shapes: list[ShapeSamples], latents: list[np.ndarray], chunk_points: int = 8192
) -> list[Canonical]:
    """Deform shapes (with their latents) to the hub in shared solves; see the module docstring."""
    from shapeflow_model import deform_many

    samples_hub = deform_many(model, [s.surface_points for s in shapes], latents, "to_hub", chunk_points)
    vertices_hub = deform_many(model, [s.vertices for s in shapes], latents, "to_hub", chunk_points)
    back = deform_many(model, [h[:ROUND_TRIP_POINTS] for h in samples_hub], latents, "from_hub", chunk_points)
    full = [k for k, s in enumerate(shapes) if s.original_vertices is not None]
    originals = {}
    if full:
        inputs = [shapes[k].original_vertices for k in full]
        deformed = deform_many(model, inputs, [latents[k] for k in full], "to_hub", chunk_points)
        originals = dict(zip(full, deformed, strict=True))
    out = []
    for k, (shape, s_hub, v_hub, s_back) in enumerate(zip(shapes, samples_hub, vertices_hub, back, strict=True)):
        error = np.linalg.norm(s_back - shape.surface_points[:ROUND_TRIP_POINTS], axis=1)
        out.append(Canonical(s_hub, v_hub, float(error.mean()), float(error.max()), originals.get(k)))
    return out


def read_samples(store_path: Path, shape_id: str) -> ShapeSamples:
    """A shape's samples and vertices, and its input mesh's vertices when preprocessing kept them."""
    _, attrs = store.read_record(store_path, "shapes", shape_id, [])
    names = ["surface_points", "vertices"] + (["original_vertices"] if "connectivity" in attrs else [])
    return ShapeSamples(**store.read_record(store_path, "shapes", shape_id, names)[0])


def canonical_keys(model: ModelManifest) -> dict[str, str]:
    """{shape_id: cache key of its canonical record} for every shape of the current latent table."""
    return {
        sid: content_key(STAGE, info.preprocess_key, info.latent_key, model.checkpoint_sha)
        for sid, info in model.shapes.items()
    }


@dataclass(frozen=True)
class Context:
    store_path: Path
    checkpoint: str
    latent_table: str
    chunk_points: int = 8192


def plan(model: ModelManifest) -> list[Item]:
    return [Item(sid, key) for sid, key in sorted(canonical_keys(model).items())]


def plan_catalog(catalog: Catalog) -> tuple[list[Item], Context]:
    """Every shape of the catalog's current latent table, and what its chunks share (the declaration's plan)."""
    model = ModelManifest.current(catalog.store_path, catalog.name)
    return plan(model), Context(catalog.store_path, model.checkpoint, model.latent_table)


def _check(ctx: Context) -> None:
    from shapeflow_model import load_model

    load_model(ctx.checkpoint, device="cpu")  # an unreadable model fails the stage, not each shape


def _prepare(ctx: Context) -> tuple[Any, dict[str, np.ndarray], Context]:
    from shapeflow_model import load_model

    model, _, _ = load_model(ctx.checkpoint)
    return model, load_latent_table(Path(ctx.latent_table)), ctx


def _run_batch(items: list[Item], state) -> list[dict[str, Any]]:
    model, latents, ctx = state
    shapes = [read_samples(ctx.store_path, it.id) for it in items]
    done = canonicalize_shapes(model, shapes, [latents[it.id] for it in items], ctx.chunk_points)
    infos = []
    for item, canonical in zip(items, done, strict=True):
        attrs = {
            "key": item.key,
            "frame": {"name": store.CANONICAL},
            "round_trip_mean": canonical.round_trip_mean,
            "round_trip_max": canonical.round_trip_max,
        }
        arrays = {"surface_canonical": canonical.surface_canonical, "vertices_canonical": canonical.vertices_canonical}
        if canonical.original_canonical is not None:
            arrays["original_canonical"] = canonical.original_canonical
        store.write_record(ctx.store_path, "canonical", item.id, arrays, attrs)
        infos.append({"round_trip_mean": canonical.round_trip_mean})
    return infos


def _run(item: Item, state) -> dict[str, Any]:
    return _run_batch([item], state)[0]


SHAPES = ItemStage(
    name=STAGE,
    group="canonical",
    prepare=_prepare,
    run=_run,
    run_batch=_run_batch,
    check=_check,
    chunk_size=8,
)


def finish(catalog_name: str, store_path: Path, model: ModelManifest, run: StageRun, seconds: float) -> dict:
    """Write the stage's manifest; returns its summary."""
    ready = run.ready
    trips = [run.records[sid]["round_trip_mean"] for sid in ready]
    summary = {
        "catalog": catalog_name,
        "shapes": len(run.items),
        **run.counts(),
        "round_trip_mean": float(np.mean(trips)) if trips else None,
        "round_trip_max": max((run.records[sid]["round_trip_max"] for sid in ready), default=None),
        "seconds": seconds,
    }
    CanonicalManifest(
        ready=tuple(ready),
        keys=run.keys,
        checkpoint=model.checkpoint,
        round_trip_mean=summary["round_trip_mean"],
        round_trip_max=summary["round_trip_max"],
        last_run=now(),
        processed=summary["processed"],
        seconds=seconds,
    ).write(store_path)
    return summary


def finish_stage(catalog: Catalog, run: StageRun, context: Context, seconds: float) -> dict[str, Any]:
    """The manifest and the summary (the declaration's finish)."""
    model = ModelManifest.current(catalog.store_path, catalog.name)
    return finish(catalog.name, catalog.store_path, model, run, seconds)
