"""Stage `correspond`: dense correspondence maps, label transfer and the Semantic Matching Score.

Maps psi(shape -> template) by nearest neighbours in canonical space are materialised for every shape
and each reference template (by default the shapes nearest the hub), for mesh vertices and surface
samples, as index + distance arrays (`correspond_shape`, pure); any other pair is computed on demand by
the same function (`pipeline.correspondence.nearest_correspondence`). A record is keyed by the canonical
keys of both ends; the SMS table is keyed by every record's key and the config.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import store
from pipeline.catalog import Catalog
from pipeline.config import config_dict
from pipeline.correspondence import nearest_correspondence, sms_markdown, sms_table, transfer_labels
from pipeline.errors import ConfigError, StoreError
from pipeline.files import atomic_write, content_key, write_json
from pipeline.records import CanonicalManifest, CorrespondManifest, ModelManifest
from pipeline.stages.base import Item, ItemStage, StageRun, now

STAGE = "correspond"


@dataclass(frozen=True)
class CorrespondConfig:
    """The catalog's `correspond:` section."""

    n_templates: int = 3
    """Reference templates every shape is mapped to: the shapes nearest the hub, unless listed."""
    templates: tuple[str, ...] = ()
    sms_pairs: int = 200
    """Random labelled pairs the Semantic Matching Score is averaged over."""
    sms_points: int = 4096
    """Points per shape the SMS uses."""
    seed: int = 0

    def __post_init__(self) -> None:
        if self.n_templates < 1 or self.sms_pairs < 0 or self.sms_points < 1:
            raise ConfigError("n_templates and sms_points must be >= 1, sms_pairs >= 0")


def vertex_labels_from_faces(faces: np.ndarray, face_labels: np.ndarray, n_vertices: int) -> np.ndarray:
    """Per-vertex label = the most frequent label among the vertex's faces (ties: smallest label)."""
    n_labels = int(face_labels.max()) + 2 if len(face_labels) else 1
    counts = np.zeros((n_vertices, n_labels), dtype=np.int64)
    # Column 0 counts unlabelled (-1) faces so that any labelled face wins over them.
    np.add.at(counts, (faces.reshape(-1), np.repeat(face_labels + 1, 3)), 1)
    counts[:, 0] = np.where(counts[:, 1:].sum(axis=1) > 0, 0, counts[:, 0])
    return counts.argmax(axis=1).astype(np.int32) - 1


@dataclass(frozen=True)
class CanonicalShape:
    """A shape in both frames: its mesh and samples (normalised), their canonical coordinates, labels."""

    vertices: np.ndarray  # (V, 3)
    faces: np.ndarray  # (F, 3)
    vertex_labels: np.ndarray  # (V,) int32, from the face labels
    vertices_canonical: np.ndarray  # (V, 3)
    surface_points: np.ndarray  # (N, 3)
    surface_normals: np.ndarray  # (N, 3)
    surface_labels: np.ndarray  # (N,) int32
    surface_canonical: np.ndarray  # (N, 3)


def load_canonical_shape(store_path: Path, shape_id: str) -> CanonicalShape:
    names = ["vertices", "faces", "face_labels", "surface_points", "surface_normals", "surface_labels"]
    shape, _ = store.read_record(store_path, "shapes", shape_id, names)
    canonical, _ = store.read_record(store_path, "canonical", shape_id, ["vertices_canonical", "surface_canonical"])
    labels = vertex_labels_from_faces(shape["faces"], shape.pop("face_labels"), len(shape["vertices"]))
    return CanonicalShape(vertex_labels=labels, **shape, **canonical)


def correspond_shape(
    shape: CanonicalShape, templates: dict[str, CanonicalShape], name: str = "shape"
) -> tuple[dict[str, np.ndarray], dict[str, float | None]]:
    """Maps of `shape` to each template, vertices and samples: index, distance and transferred labels as
    arrays "<template>__<vertex|sample>_<index|distance|labels>", and per template the share of labelled
    samples whose transferred label agrees with their own (None without labels)."""
    arrays: dict[str, np.ndarray] = {}
    agreement: dict[str, float | None] = {}
    for template, ref in templates.items():
        for part, canon, ref_canon, ref_labels in (
            ("vertex", shape.vertices_canonical, ref.vertices_canonical, ref.vertex_labels),
            ("sample", shape.surface_canonical, ref.surface_canonical, ref.surface_labels),
        ):
            index, distance = nearest_correspondence(canon, ref_canon, name=f"{name}->{template} {part}s")
            transferred = transfer_labels(index, ref_labels).astype(np.int32)
            arrays.update({f"{template}__{part}_index": index, f"{template}__{part}_distance": distance})
            arrays[f"{template}__{part}_labels"] = transferred
        own, transferred = shape.surface_labels, arrays[f"{template}__sample_labels"]
        mask = own >= 0
        agreement[template] = float((transferred[mask] == own[mask]).mean()) if mask.any() else None
    return arrays, agreement


def sms_scores(shapes: dict[str, CanonicalShape], cfg: CorrespondConfig) -> dict[str, Any]:
    """The SMS table (ShapeFlow's canonical space against the original-space baseline) over `shapes`."""
    points = {sid: (s.surface_points, s.surface_canonical, s.surface_labels) for sid, s in shapes.items()}
    return sms_table(points, cfg.sms_pairs, seed=cfg.seed, n_points=cfg.sms_points)


def choose_reference_templates(cfg: CorrespondConfig, latents: dict[str, np.ndarray], where: str) -> list[str]:
    """The listed templates (each must be a canonical shape), else the `n_templates` nearest the hub."""
    from shapeflow_model import choose_templates

    if cfg.templates:
        missing = sorted(set(cfg.templates) - set(latents))
        if missing:
            raise ConfigError(f"{where}.templates: not canonical shapes: {missing}")
        return list(cfg.templates)
    return choose_templates(latents, cfg.n_templates)


@dataclass(frozen=True)
class Context:
    store_path: Path
    templates: tuple[str, ...]


def plan(catalog: Catalog, model: ModelManifest) -> tuple[list[Item], Context]:
    canonical = CanonicalManifest.read(catalog.store_path)
    canonical_keys = canonical.keys if canonical else {}
    shape_ids = sorted(sid for sid in model.shapes if sid in canonical_keys)
    if not shape_ids:
        raise StoreError(f"catalog {catalog.name!r}: no canonical shapes; run `shapeflow canonicalize` first")
    latents = model.latents()
    cfg = catalog.config(STAGE)
    templates = choose_reference_templates(cfg, {sid: latents[sid] for sid in shape_ids}, f"catalog {catalog.name!r}")
    template_keys = [canonical_keys[t] for t in templates]
    items = [Item(sid, content_key(STAGE, canonical_keys[sid], templates, template_keys)) for sid in shape_ids]
    return items, Context(catalog.store_path, tuple(templates))


def _prepare(ctx: Context) -> tuple[Context, dict[str, CanonicalShape]]:
    return ctx, {t: load_canonical_shape(ctx.store_path, t) for t in ctx.templates}


def _run(item: Item, state) -> dict[str, Any]:
    ctx, refs = state
    shape = refs.get(item.id) or load_canonical_shape(ctx.store_path, item.id)
    arrays, agreement = correspond_shape(shape, refs, item.id)
    attrs = {"key": item.key, "templates": list(ctx.templates), "label_agreement": agreement}
    store.write_record(ctx.store_path, "correspondence", item.id, arrays, attrs)
    return {}


SHAPES = ItemStage(name=STAGE, group="correspondence", prepare=_prepare, run=_run, chunk_size=8)


def sms_key(run: StageRun, cfg: CorrespondConfig) -> str:
    return content_key("sms", sorted(run.keys.items()), config_dict(cfg))


def write_sms(catalog: Catalog, sms: dict[str, Any]) -> dict[str, Any]:
    """The SMS table as JSON and Markdown in the catalog's reports (the HTML report embeds the Markdown)."""
    write_json(catalog.layout.sms_json, sms)
    atomic_write(catalog.layout.sms_table, sms_markdown(sms) + "\n")
    return sms


def finish(catalog: Catalog, run: StageRun, templates: tuple[str, ...], sms: dict, seconds: float) -> dict:
    """Write the stage's manifest; returns its summary."""
    summary = {
        "catalog": catalog.name,
        "shapes": len(run.items),
        "templates": list(templates),
        **run.counts(),
        "sms": {k: sms[k] for k in ("canonical", "baseline")},
        "sms_markdown": sms_markdown(sms),
        "seconds": seconds,
    }
    CorrespondManifest(
        ready=tuple(run.ready),
        keys=run.keys,
        templates=tuple(templates),
        sms_key=sms_key(run, catalog.config(STAGE)),
        sms={k: v for k, v in sms.items() if k != "pairs"} | {"pairs": []},
        last_run=now(),
        processed=summary["processed"],
        seconds=seconds,
    ).write(catalog.store_path)
    return summary
