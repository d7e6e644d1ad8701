"""Stage `correspond`: dense correspondence maps, label transfer, the Semantic Matching Score, and the
correspondence error against ground truth.

Maps psi(shape -> template) by nearest neighbours in canonical space are materialised for every shape
and each reference template (by default the shapes nearest the hub), for mesh vertices, surface samples
and the input mesh's own vertices (full resolution, when preprocessing kept them), as index + distance
arrays (`correspond_shape`, pure); any other pair is computed on demand by the same function
(`pipeline.correspondence.nearest_correspondence`). A record is keyed by the canonical keys of both ends;
the scores (SMS table, correspondence error) by every record's key and the config.

Where shapes share one connectivity (the input meshes of a registered or posed collection: vertex v of one
is vertex v of the other), the true dense correspondence is known, and `correspondence_errors` measures the
maps against it on random pairs (`pipeline.correspondence_error`): canonical space against the
original-space nearest neighbour, written to the catalog's `correspondence.json`.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import outputs, store
from pipeline.catalog import Catalog
from pipeline.config import config_dict
from pipeline.correspondence import nearest_correspondence, random_pairs, sms_markdown, sms_table, transfer_labels
from pipeline.correspondence_error import error_record, pair_errors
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
    error_pairs: int = 200
    """Random pairs of shapes sharing connectivity the correspondence error is measured on (both ways)."""
    seed: int = 0

    def __post_init__(self) -> None:
        if self.n_templates < 1 or self.sms_pairs < 0 or self.sms_points < 1 or self.error_pairs < 0:
            raise ConfigError("n_templates and sms_points must be >= 1, sms_pairs and error_pairs >= 0")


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
    # the input mesh at full resolution (its own vertex order), when preprocessing kept it
    original_vertices: np.ndarray | None = None  # (V0, 3) normalised
    original_faces: np.ndarray | None = None  # (F0, 3)
    original_labels: np.ndarray | None = None  # (V0,) int32, from its face labels
    original_canonical: np.ndarray | None = None  # (V0, 3)
    connectivity: str = ""  # equal for shapes whose input meshes share one connectivity


def load_canonical_shape(store_path: Path, shape_id: str, original: bool = True) -> CanonicalShape:
    """A shape in both frames; `original`: with its input mesh at full resolution when it was kept."""
    names = ["vertices", "faces", "face_labels", "surface_points", "surface_normals", "surface_labels"]
    _, attrs = store.read_record(store_path, "shapes", shape_id, [])
    full = original and "connectivity" in attrs
    if full:
        names += ["original_vertices", "original_faces", "original_face_labels"]
    shape, _ = store.read_record(store_path, "shapes", shape_id, names)
    canonical_names = ["vertices_canonical", "surface_canonical"] + (["original_canonical"] if full else [])
    canonical, _ = store.read_record(store_path, "canonical", shape_id, canonical_names)
    labels = vertex_labels_from_faces(shape["faces"], shape.pop("face_labels"), len(shape["vertices"]))
    if full:
        faces, face_labels = shape["original_faces"], shape.pop("original_face_labels")
        shape["original_labels"] = vertex_labels_from_faces(faces, face_labels, len(shape["original_vertices"]))
    return CanonicalShape(vertex_labels=labels, connectivity=attrs.get("connectivity", ""), **shape, **canonical)


def correspond_shape(
    shape: CanonicalShape, templates: dict[str, CanonicalShape], name: str = "shape"
) -> tuple[dict[str, np.ndarray], dict[str, float | None]]:
    """Maps of `shape` to each template, vertices and samples (and input-mesh vertices, when both have them):
    index, distance and transferred labels as arrays "<template>__<vertex|sample|original>_<index|distance|
    labels>", and per template the share of labelled samples whose transferred label agrees with their own
    (None without labels)."""
    arrays: dict[str, np.ndarray] = {}
    agreement: dict[str, float | None] = {}
    for template, ref in templates.items():
        parts = [
            ("vertex", shape.vertices_canonical, ref.vertices_canonical, ref.vertex_labels),
            ("sample", shape.surface_canonical, ref.surface_canonical, ref.surface_labels),
        ]
        if shape.original_canonical is not None and ref.original_canonical is not None:
            parts.append(("original", shape.original_canonical, ref.original_canonical, ref.original_labels))
        for part, canon, ref_canon, ref_labels in parts:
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


def error_pairs(connectivity: dict[str, str], n_pairs: int, seed: int) -> list[tuple[str, str]]:
    """Random distinct pairs of shapes that share connectivity ({id: its connectivity key}; "" for none),
    shared out over the groups of one connectivity in proportion to their pairs; sorted ids, seeded."""
    groups: dict[str, list[str]] = {}
    for sid in sorted(connectivity):
        if connectivity[sid]:
            groups.setdefault(connectivity[sid], []).append(sid)
    sizes = {key: len(ids) * (len(ids) - 1) // 2 for key, ids in groups.items()}
    total = sum(sizes.values())
    pairs = []
    for key, ids in sorted(groups.items()):
        count = int(round(n_pairs * sizes[key] / total)) if total else 0
        pairs += [(ids[i], ids[j]) for i, j in random_pairs(len(ids), count, seed)]
    return pairs


def correspondence_errors(pairs: list[tuple[str, str]], load: Callable[[str], CanonicalShape]) -> dict[str, Any] | None:
    """The correspondence error against ground truth of the maps between every pair, both ways (the
    error file's content: `pipeline.correspondence_error.error_record`); None without pairs."""
    if not pairs:
        return None
    canonical, original = [], []
    for a, b in pairs:
        sa, sb = load(a), load(b)
        for src, dst in ((sa, sb), (sb, sa)):
            c, o = pair_errors(
                src.original_vertices, dst.original_vertices, src.original_canonical, dst.original_canonical
            )
            canonical.append(c)
            original.append(o)
    return error_record(canonical, original, len(pairs))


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


def scores_key(run: StageRun, cfg: CorrespondConfig) -> str:
    """What the scores (SMS table, correspondence error) depend on: every map's key and the config."""
    return content_key("sms", sorted(run.keys.items()), config_dict(cfg))


def score(store_path: Path, shape_ids: list[str], cfg: CorrespondConfig) -> tuple[dict[str, Any], dict | None]:
    """(the SMS table, the correspondence error against ground truth or None) over `shape_ids`."""
    shapes = {sid: load_canonical_shape(store_path, sid, original=False) for sid in shape_ids}
    pairs = error_pairs({sid: s.connectivity for sid, s in shapes.items()}, cfg.error_pairs, cfg.seed)
    full = functools.lru_cache(maxsize=64)(lambda sid: load_canonical_shape(store_path, sid))
    return sms_scores(shapes, cfg), correspondence_errors(pairs, full)


def write_scores(catalog: Catalog, sms: dict[str, Any], errors: dict[str, Any] | None) -> dict[str, dict[str, int]]:
    """The SMS table as JSON and Markdown in the catalog's reports (the HTML report embeds the Markdown), and
    the correspondence error file when there is ground truth (else no such file); returns their ledger (the
    manifest keeps it: a score file deleted or altered is written again by the next run)."""
    layout = catalog.layout
    write_json(layout.sms_json, sms)
    atomic_write(layout.sms_table, sms_markdown(sms) + "\n")
    if errors is None:
        layout.correspondence_error.unlink(missing_ok=True)
    else:
        write_json(layout.correspondence_error, errors)
    written = [layout.sms_json, layout.sms_table] + ([] if errors is None else [layout.correspondence_error])
    return outputs.ledger(layout.reports, written)


def scores_problem(catalog: Catalog, previous: CorrespondManifest | None) -> str | None:
    """None when the score files are the ones the manifest's ledger lists, else what is wrong, naming the file
    (a manifest of an older version, with no ledger, has its files written again once)."""
    if previous is None or not previous.files:
        return "the score files were written without a ledger"
    return outputs.problem(catalog.layout.reports, previous.files)


def error_summary(errors: dict[str, Any] | None) -> dict[str, Any]:
    """The correspondence error without its curves (the manifest's and the summary's)."""
    return {k: {f: v for f, v in e.items() if f != "curve"} for k, e in (errors or {}).items()}


def error_markdown(errors: dict[str, Any]) -> str:
    """A Markdown table of the correspondence error (mean and shares within, per map)."""
    thresholds = list(next(iter(errors.values()))["within"])
    names = {"canonical": "ShapeFlow, canonical space", "original": "Nearest neighbour, original space"}
    lines = [
        "| map | mean error | " + " | ".join(f"within {float(t):.0%}" for t in thresholds) + " | pairs |",
        "|---|---:|" + "---:|" * (len(thresholds) + 1),
    ]
    for key in ("original", "canonical"):
        e = errors[key]
        cells = [f"{e['within'][t]:.3f}" for t in thresholds]
        lines.append(f"| {names[key]} | {e['mean_error']:.4f} | " + " | ".join(cells) + f" | {e['pairs']} |")
    return "\n".join(lines) + "\n"


def finish(
    catalog: Catalog,
    run: StageRun,
    templates: tuple[str, ...],
    sms: dict,
    errors: dict | None,
    seconds: float,
    files: dict[str, dict[str, int]] | None = None,
) -> dict:
    """Write the stage's manifest; returns its summary."""
    summary = {
        "catalog": catalog.name,
        "shapes": len(run.items),
        "templates": list(templates),
        **run.counts(),
        "sms": {k: sms[k] for k in ("canonical", "baseline")},
        "sms_markdown": sms_markdown(sms),
        "correspondence_error": error_summary(errors),
        "seconds": seconds,
    }
    CorrespondManifest(
        ready=tuple(run.ready),
        keys=run.keys,
        templates=tuple(templates),
        sms_key=scores_key(run, catalog.config(STAGE)),
        sms={k: v for k, v in sms.items() if k != "pairs"} | {"pairs": []},
        correspondence_error=error_summary(errors),
        files=files or {},
        last_run=now(),
        processed=summary["processed"],
        seconds=seconds,
    ).write(catalog.store_path)
    return summary


def plan_catalog(catalog: Catalog) -> tuple[list[Item], Context]:
    """The declaration's plan: `plan` on the catalog's current model."""
    return plan(catalog, ModelManifest.current(catalog.store_path, catalog.name))


def finish_stage(catalog: Catalog, run: StageRun, context: Context, seconds: float) -> dict[str, Any]:
    """The scores (reused while the maps, the config and the score files are as the manifest says; else
    scored and written anew), then the manifest; returns the summary (the declaration's finish)."""
    cfg = catalog.config(STAGE)
    previous = CorrespondManifest.read(catalog.store_path)
    current = previous is not None and previous.sms_key == scores_key(run, cfg)
    if current and scores_problem(catalog, previous) is None:
        sms, errors, files = previous.sms, previous.correspondence_error or None, previous.files
    else:
        sms, errors = score(catalog.store_path, run.ready, cfg)
        files = write_scores(catalog, sms, errors)
    return finish(catalog, run, context.templates, sms, errors, seconds, files)
