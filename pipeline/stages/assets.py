"""Stage `assets`: the deformed asset library.

For each target shape, its top-k templates (nearest in latent space) are deformed into it: the template's
own mesh (its style: connectivity, details) moved by Phi_template->target (the target's structure).
`build_asset` (pure) gives the deformed mesh, every vertex annotated with its canonical coordinates (also
as RGB colour), the part label transferred from the target and the index of its corresponding target
vertex, and its quality figures. Beside it, at full resolution (`build_full_asset`, when preprocessing kept
the input meshes): the template's input mesh moved the same way, each vertex annotated likewise against
the target's input mesh (its `target_vertex` indexes the target's input vertices). Each asset is written as
PLY and GLB (`<asset_id>.ply`, and `<asset_id>.full.ply` at full resolution), its per-vertex maps go to the
store (`assets/<asset_id>`), and an index of the library (CSV + Parquet) lists every asset. An asset's key
is its (template, target, model) and the options that change its files (formats, quality samples, frame,
full resolution), so that raising `top_k` builds only the new assets.

Each asset's QA row (`ROW_QUALITY`, from `pipeline.assets.asset_quality`): Chamfer-L1, volume ratio,
degenerate faces, self-intersection, closed or not, the template's own state before deformation (closed,
self-intersecting: computed once per template and chunk; a template that already self-intersects is named
as the cause), the map's smallest local squeeze at the template's vertices (its Jacobian's smallest
singular value, central differences: one more solve of 6 V points), and the verdict: `clean` (not
self-intersecting, closed where the template is closed) with its `flaws`; the full-resolution asset's
own (`full_quality`: the same figures but the Chamfer and the squeeze, against the template's input mesh)
as `full_*` columns. The index's `clean` and `full_clean` columns and the summary's share of clean assets
flag an unclean asset; none is shipped as if clean.

The template's mesh (`template_mesh`, `pipeline.assets.template`): by default its own mesh at full
resolution (the input mesh where preprocessing kept it), remeshed to even, well-shaped faces of
`remesh_edge` x its diagonal (pymeshlab), once per template: a record `templates/<template>` keyed by the
source mesh's checksum, the options and the library's version (`template_key`), reused by every asset of
that template and by the next run, recomputed when one of them changes; its own state (closed,
self-intersecting) is kept with it. A remesh that fails or opens a closed mesh keeps the template's own mesh,
and the asset's row says so (`template_note`). "simplified" deforms the simplified mesh the space was trained
on (before issue 22: most assets self-intersect, bench/results/template_mesh.md), "full" the input mesh.
The asset's own mesh (`<asset_id>.ply`, the record's `faces`) is the prepared template's.

The library is portable: the index names each file relative to the index's own folder, and each file
carries what it needs to be read alone (template, target, label names, its frame and the 4x4 transforms
to the target's original and normalised frames). Files are written in the target's normalised frame (the
unit cube the store, the quality figures and the report use) unless `frame: original` asks for the target's
original frame (its source mesh's coordinates).
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import outputs, store
from pipeline.assets import (
    TEMPLATE_MESHES,
    AnnotatedMesh,
    PreparedTemplate,
    SourceMesh,
    asset_quality,
    smallest_local_squeeze,
    surface_quality,
    template_state,
    write_asset_glb,
    write_asset_ply,
    write_library_index,
)
from pipeline.assets.template import TEMPLATE_VERSION, prepare_template, template_key
from pipeline.catalog import Catalog
from pipeline.correspondence import nearest_correspondence, transfer_labels
from pipeline.errors import ConfigError, StoreError
from pipeline.files import content_key
from pipeline.layout import CatalogLayout
from pipeline.records import AssetsManifest, CanonicalManifest, ModelManifest, load_latent_table
from pipeline.stages.base import Item, ItemStage, StageRun, now
from pipeline.stages.correspond import CanonicalShape, load_canonical_shape, vertex_labels_from_faces

STAGE = "assets"
TEMPLATES = "templates"  # the store group of the prepared templates (one record per template)
FORMATS = ("ply", "glb")
FRAMES = ("normalised", "original")
# What an asset's QA row holds, in its key: raised when the row gains columns, so that a library built
# before is measured again (2: closed, the template's own state, the smallest local squeeze, clean; 3: the
# template's mesh and its note).
QUALITY_ROW = 3
ROW_QUALITY = (
    "chamfer_l1",
    "volume_ratio",
    "degenerate_faces",
    "self_intersects",
    "clean",
    "n_vertices",
    "closed",
    "template_closed",
    "template_self_intersects",
    "smallest_local_squeeze",
    "flaws",
    "template_mesh",
    "template_note",
)
# The full-resolution asset's own figures (`surface_quality`), as "full_<name>" columns (empty without one).
FULL_QUALITY = ("clean", "closed", "self_intersects", "template_closed", "template_self_intersects", "flaws")


@dataclass(frozen=True)
class AssetsConfig:
    """The catalog's `assets:` section."""

    top_k: int = 3
    """Templates deformed into each target (nearest in latent space first)."""
    formats: tuple[str, ...] = FORMATS
    """Mesh formats written per asset."""
    quality_samples: int = 30_000
    """Points sampled on the deformed mesh for its Chamfer-L1 to the target."""
    frame: str = "normalised"
    """Frame of the asset files: "normalised" (the target's unit cube, as in the store) or "original"
    (the target's own coordinates); either way each file names its frame and the transforms to both."""
    full_resolution: bool = True
    """Also the template's input mesh moved into the target (where preprocessing kept the input meshes)."""
    full_quality: bool = True
    """Also the full-resolution asset's QA columns (`full_*`: closed, self-intersecting, its template's own
    state, clean): about 0.15 s per asset of 2,600 faces (bench/results/asset_quality.md), growing with
    the faces; false leaves them empty (not measured)."""
    template_mesh: str = "remeshed"
    """The template mesh each asset deforms (`pipeline.assets.template`): "remeshed" (its input mesh, or
    its simplified mesh where none was kept, remeshed to even faces of `remesh_edge`), "full" (its input
    mesh as it is) or "simplified" (the simplified mesh, as before issue 22)."""
    remesh_edge: float = 0.02
    """Edge length of the remeshed template, as a fraction of its bounding-box diagonal."""

    def __post_init__(self) -> None:
        bad = sorted(set(self.formats) - set(FORMATS))
        if bad:
            raise ConfigError(f"formats: unknown format(s) {bad}; valid are {sorted(FORMATS)}")
        if self.frame not in FRAMES:
            raise ConfigError(f"frame: {self.frame!r} is not one of {list(FRAMES)}")
        if self.top_k < 1:
            raise ConfigError("top_k must be >= 1")
        if self.template_mesh not in TEMPLATE_MESHES:
            raise ConfigError(f"template_mesh: {self.template_mesh!r} is not one of {list(TEMPLATE_MESHES)}")
        if not 0.002 <= self.remesh_edge <= 0.2:
            raise ConfigError(f"remesh_edge: {self.remesh_edge} is not in [0.002, 0.2] (of the diagonal)")


def asset_id(template: str, target: str) -> str:
    return f"{template}__to__{target}"


@dataclass(frozen=True)
class Asset:
    """A template deformed into a target: the annotated mesh and its quality figures."""

    mesh: AnnotatedMesh
    quality: dict[str, Any]
    label_agreement_with_template: float


def build_asset(
    model: Any,
    latents: dict[str, np.ndarray],
    template_id: str,
    template: CanonicalShape,
    target_id: str,
    target: CanonicalShape,
    quality_samples: int = 30_000,
    template_quality: dict[str, bool] | None = None,
) -> Asset:
    """Deform the template's mesh into the target and annotate it (see the module docstring). Its quality
    (`asset_quality`) with the template's own state (`template_quality`: `template_state`, computed when
    not given) and the map's smallest local squeeze at the template's vertices."""
    from shapeflow_model import deform_points

    name = asset_id(template_id, target_id)

    def move(points: np.ndarray) -> np.ndarray:
        return deform_points(model, latents, points, template_id, target_id)

    deformed = move(template.vertices)
    canonical = template.vertices_canonical  # Phi_t0(v): shared by the template and its deformation
    index, distance = nearest_correspondence(canonical, target.vertices_canonical, name=name)
    labels = transfer_labels(index, target.vertex_labels).astype(np.int32)
    quality = asset_quality(
        deformed,
        template.faces,
        template.vertices,
        target.surface_points,
        target.surface_normals,
        n_samples=quality_samples,
        template=template_quality,
        name=name,
    )
    quality["smallest_local_squeeze"] = smallest_local_squeeze(move, template.vertices)
    mesh = AnnotatedMesh(deformed, template.faces, canonical, labels, index, distance)
    return Asset(mesh, quality, float((labels == template.vertex_labels).mean()))


def build_full_asset(
    model: Any,
    latents: dict[str, np.ndarray],
    template_id: str,
    template: CanonicalShape,
    target_id: str,
    target: CanonicalShape,
) -> AnnotatedMesh | None:
    """The template's input mesh moved into the target, annotated against the target's input mesh (its
    canonical coordinates, the target's label and input vertex it corresponds to); None when either shape's
    input mesh was not kept."""
    from shapeflow_model import deform_points

    if template.original_canonical is None or target.original_canonical is None:
        return None
    name = f"{asset_id(template_id, target_id)} (full resolution)"
    deformed = deform_points(model, latents, template.original_vertices, template_id, target_id)
    index, distance = nearest_correspondence(template.original_canonical, target.original_canonical, name=name)
    labels = transfer_labels(index, target.original_labels).astype(np.int32)
    return AnnotatedMesh(deformed, template.original_faces, template.original_canonical, labels, index, distance)


def index_row(
    aid: str, template: str, target: str, asset: Asset, files: dict[str, str], full: dict[str, Any] | None = None
) -> dict[str, Any]:
    """The asset's row of the library index (LIBRARY_COLUMNS, then extras); `files` relative to the index;
    `full`: the full-resolution asset's `surface_quality` (its FULL_QUALITY columns, None without one)."""
    q = asset.quality
    return {
        "asset_id": aid,
        "template": template,
        "target": target,
        **{k: q[k] for k in ROW_QUALITY},
        "file_ply": files.get("ply", ""),
        "file_glb": files.get("glb", ""),
        "file_full_ply": files.get("full.ply", ""),
        "file_full_glb": files.get("full.glb", ""),
        "normal_consistency": q.get("normal_consistency"),
        "label_agreement_with_template": asset.label_agreement_with_template,
        **{f"full_{k}": None if full is None else full[k] for k in FULL_QUALITY},
    }


def full_quality(
    template_id: str, template: CanonicalShape, full: AnnotatedMesh, own: dict[str, bool] | None = None
) -> dict[str, Any]:
    """The full-resolution asset's figures (`surface_quality`: closed, self-intersecting, the template's
    input mesh's own state `own` (computed when not given), the verdict) against the template's input mesh."""
    name = f"{template_id} (full resolution)"
    return surface_quality(full.vertices, full.faces, template.original_vertices, template=own, name=name)


def file_metadata(
    template: str,
    target: str,
    target_attrs: dict[str, Any],
    frame: str,
    checkpoint_sha: str,
    label_names: tuple[str, ...],
) -> tuple[dict[str, Any], np.ndarray | None]:
    """What every asset file says about itself, and the 4x4 matrix that takes the stored (normalised)
    vertices into the file's frame (None: the file is in the normalised frame)."""
    to_original = np.asarray(target_attrs["frame"]["to_original"])  # its rotation included
    to_file = to_original if frame == "original" else None
    meta = {
        "template": template,
        "target": target,
        "frame": f"target {frame}",
        "units": "target original units" if to_file is not None else "target unit cube",
        # row-major 4x4, column vectors: [x' 1] = M [x 1]
        "to_original": (np.eye(4) if to_file is not None else to_original).tolist(),
        "to_normalised": (np.linalg.inv(to_original) if to_file is not None else np.eye(4)).tolist(),
        "canonical": "per-vertex canonical (hub) coordinates, unit-cube units; colours show them as RGB",
        "label_names": list(label_names),
        "model_checkpoint_sha256": checkpoint_sha,
    }
    return meta, to_file


def transformed(mesh: AnnotatedMesh, matrix: np.ndarray | None) -> AnnotatedMesh:
    if matrix is None:
        return mesh
    return dataclasses.replace(mesh, vertices=mesh.vertices @ matrix[:3, :3].T + matrix[:3, 3])


def source_meshes(store_path: Path, template_id: str, shape: CanonicalShape) -> tuple[SourceMesh, SourceMesh | None]:
    """The template's simplified mesh and its input mesh (None where preprocessing did not keep it)."""
    full = shape.original_vertices is not None
    names = ["face_labels"] + (["original_face_labels"] if full else [])
    labels, _ = store.read_record(store_path, "shapes", template_id, names)
    simplified = SourceMesh(shape.vertices, shape.faces, labels["face_labels"])
    if not full:
        return simplified, None
    return simplified, SourceMesh(shape.original_vertices, shape.original_faces, labels["original_face_labels"])


def prepared_template(
    store_path: Path, template_id: str, shape: CanonicalShape, cfg: AssetsConfig
) -> tuple[PreparedTemplate, dict[str, bool]]:
    """The template's mesh for `cfg.template_mesh` and its own state (`template_state`): its record
    `templates/<template_id>` when that carries the current key (`template_key`) and is whole, else prepared
    (`prepare_template`) and recorded."""
    simplified, full = source_meshes(store_path, template_id, shape)
    key = template_key(cfg.template_mesh, cfg.remesh_edge, simplified, full)
    if store.list_records(store_path, TEMPLATES).get(template_id, {}).get("key") == key:
        try:
            arrays, attrs = store.read_record(store_path, TEMPLATES, template_id)
            mesh = PreparedTemplate(
                arrays["vertices"], arrays["faces"], arrays["face_labels"], attrs["mesh"], attrs["note"]
            )
            return dataclasses.replace(mesh, faces_before=attrs["faces_before"]), attrs["state"]
        except (StoreError, KeyError):  # damaged, or gone since it was listed: prepared anew
            pass
    mesh = prepare_template(cfg.template_mesh, simplified, full, cfg.remesh_edge, name=template_id)
    own = template_state(mesh.vertices, mesh.faces, name=f"{template_id} ({mesh.mesh} mesh)")
    arrays = {"vertices": mesh.vertices, "faces": mesh.faces, "face_labels": mesh.face_labels}
    attrs = {"key": key, "mesh": mesh.mesh, "note": mesh.note, "faces_before": mesh.faces_before, "state": own}
    try:
        store.write_record(store_path, TEMPLATES, template_id, arrays, attrs)
    except OSError:  # two workers preparing one template at once: the other's record (the same mesh) stands
        if store.list_records(store_path, TEMPLATES).get(template_id, {}).get("key") != key:
            raise
    return mesh, own


def as_template(model: Any, latents: dict, template_id: str, shape: CanonicalShape, mesh: PreparedTemplate):
    """The template shape with the prepared mesh in place of its simplified one: its vertex labels from the
    mesh's face labels, its canonical coordinates those of the shape's mesh it is (else one solve to the hub)."""
    from shapeflow_model import deform_points

    if mesh.mesh == "simplified":
        canonical = shape.vertices_canonical
    elif mesh.mesh == "full":
        canonical = shape.original_canonical
    else:
        canonical = deform_points(model, latents, mesh.vertices.astype(np.float32), template_id, None)
    labels = vertex_labels_from_faces(mesh.faces, mesh.face_labels, len(mesh.vertices))
    return dataclasses.replace(
        shape, vertices=mesh.vertices, faces=mesh.faces, vertex_labels=labels, vertices_canonical=canonical
    )


def _write_files(ctx: Context, aid: str, target: str, mesh: AnnotatedMesh, meta: dict, prefix: str = "") -> dict:
    """The asset's files in the configured formats ({"<prefix>ply": path relative to the index, ...})."""
    files = {}
    for fmt in ctx.cfg.formats:
        path = ctx.layout.asset_file(target, aid, prefix + fmt)
        if fmt == "ply":
            comments = [f"template {meta['template']}", f"target {target}", f"resolution {meta['resolution']}"]
            write_asset_ply(path, mesh, comments, meta)
        else:
            write_asset_glb(path, mesh, meta, aid)
        files[prefix + fmt] = os.path.relpath(path, ctx.layout.library_index.parent)
    return files


@dataclass(frozen=True)
class Context:
    layout: CatalogLayout
    checkpoint: str
    latent_table: str
    cfg: AssetsConfig
    checkpoint_sha: str = ""
    label_names: tuple[str, ...] = ()


def plan(catalog: Catalog, model: ModelManifest) -> tuple[list[Item], Context]:
    """Every (template, target) pair the library wants now, keyed by what changes it."""
    from shapeflow_model import nearest_in_latent

    cfg: AssetsConfig = catalog.config(STAGE)
    canonical = CanonicalManifest.read(catalog.store_path)
    canonical_keys = canonical.keys if canonical else {}
    shape_ids = sorted(sid for sid in model.shapes if sid in canonical_keys)
    if len(shape_ids) < 2:
        raise StoreError(f"catalog {catalog.name!r}: assets need at least 2 canonical shapes")
    latents = model.latents()
    active = {sid: latents[sid] for sid in shape_ids}
    files_key = {
        "formats": list(cfg.formats),
        "quality_samples": cfg.quality_samples,
        "frame": cfg.frame,
        "full_resolution": cfg.full_resolution,
        "full_quality": cfg.full_quality,
        "quality_row": QUALITY_ROW,
        "template_mesh": cfg.template_mesh,
        "template_version": TEMPLATE_VERSION,
    }
    if cfg.template_mesh == "remeshed":
        from pipeline.geometry.remesh import remesh_library

        files_key |= {"remesh_edge": cfg.remesh_edge, "remesh_library": remesh_library()}
    items = []
    for target in shape_ids:
        for template in nearest_in_latent(active, target, cfg.top_k):
            key = content_key(STAGE, canonical_keys[template], canonical_keys[target], model.checkpoint_sha, files_key)
            aid = asset_id(template, target)
            items.append(Item(aid, key, aid, (template, target)))
    context = Context(
        catalog.layout, model.checkpoint, model.latent_table, cfg, model.checkpoint_sha, tuple(catalog.label_names)
    )
    return items, context


def _prepare(ctx: Context) -> dict[str, Any]:
    from shapeflow_model import load_model

    model, _, _ = load_model(ctx.checkpoint)
    return {
        "ctx": ctx,
        "model": model,
        "latents": load_latent_table(Path(ctx.latent_table)),
        "shapes": {},
        "frames": {},
        "templates": {},  # each template's own state (template_state) by id, and by (id, "full") its input mesh's
    }


def _run(item: Item, state: dict[str, Any]) -> dict[str, Any]:
    ctx: Context = state["ctx"]
    shapes = state["shapes"]
    template_id, target_id = item.data
    for sid in item.data:
        if sid not in shapes:
            shapes[sid] = load_canonical_shape(ctx.layout.store, sid)
    own = state["templates"]
    if template_id not in own:
        template = shapes[template_id]
        if ctx.cfg.template_mesh == "simplified":  # as before issue 22: the mesh the space was trained on
            mesh = PreparedTemplate(template.vertices, template.faces, np.zeros(0, np.int32), "simplified")
            own[template_id] = template, template_state(template.vertices, template.faces, name=template_id), mesh
        else:
            mesh, mesh_state = prepared_template(ctx.layout.store, template_id, template, ctx.cfg)
            prepared = as_template(state["model"], state["latents"], template_id, template, mesh)
            own[template_id] = prepared, mesh_state, mesh
    template, template_own, mesh = own[template_id]
    asset = build_asset(
        state["model"],
        state["latents"],
        template_id,
        template,
        target_id,
        shapes[target_id],
        ctx.cfg.quality_samples,
        template_own,
    )
    asset.quality.update(template_mesh=mesh.mesh, template_note=mesh.note)
    if target_id not in state["frames"]:
        state["frames"][target_id] = store.read_record(ctx.layout.store, "shapes", target_id, [])[1]
    meta, to_file = file_metadata(
        template_id, target_id, state["frames"][target_id], ctx.cfg.frame, ctx.checkpoint_sha, ctx.label_names
    )
    full = None
    if ctx.cfg.full_resolution:
        full = build_full_asset(
            state["model"], state["latents"], template_id, shapes[template_id], target_id, shapes[target_id]
        )
    full_q = None
    if full is not None and ctx.cfg.full_quality:
        template = shapes[template_id]
        if (template_id, "full") not in own:
            own[(template_id, "full")] = template_state(
                template.original_vertices, template.original_faces, name=f"{template_id} (full resolution)"
            )
        full_q = full_quality(template_id, template, full, own[(template_id, "full")])
    simplified = {**meta, "resolution": "simplified"}
    files = _write_files(ctx, item.id, target_id, transformed(asset.mesh, to_file), simplified)
    if full is not None:
        own = {**meta, "resolution": "full"}
        files |= _write_files(ctx, item.id, target_id, transformed(full, to_file), own, "full.")
    row = index_row(item.id, template_id, target_id, asset, files, full_q)
    record_dir = ctx.layout.store / "assets" / item.id
    written = outputs.ledger(record_dir, [ctx.layout.library_index.parent / f for f in files.values()])
    m = asset.mesh
    arrays = {
        "vertices": m.vertices,
        "faces": m.faces,
        "canonical": m.canonical,
        "labels": m.labels,
        "target_vertex": m.target_vertex,
        "target_distance": m.target_distance,
    }
    if full is not None:
        arrays.update(
            original_vertices=full.vertices,
            original_canonical=full.canonical,
            original_labels=full.labels,
            original_target_vertex=full.target_vertex,
            original_target_distance=full.target_distance,
        )
    frame = {"name": store.TARGET, "to_original": state["frames"][target_id]["frame"]["to_original"]}
    attrs = {"key": item.key, "row": row, "frame": frame, "label_names": list(ctx.label_names)}
    attrs[outputs.FILES_ATTR] = written
    store.write_record(ctx.layout.store, "assets", item.id, arrays, attrs)
    return {}


PAIRS = ItemStage(name=STAGE, group="assets", prepare=_prepare, run=_run, chunk_size=6, unit="asset")


def _files_whole(layout: CatalogLayout, aid: str, attrs: dict[str, Any]) -> bool:
    """Whether every file the asset's record lists is there with its size (the index lists no other)."""
    return outputs.problem(layout.store / "assets" / aid, attrs.get(outputs.FILES_ATTR), deep=False) is None


def remove_unwanted(catalog: Catalog, run: StageRun) -> list[str]:
    """Remove the records of assets the library no longer wants (a template or target changed or gone, a
    lower top_k) and of the prepared templates no wanted asset deforms, then every file under the assets
    folder that no remaining record owns (their files, a format no longer written) but the index; returns
    the removed asset ids. Holding the store's lock."""
    layout, wanted = catalog.layout, {item.id for item in run.items}
    gone = sorted(set(run.records) - wanted)
    for aid in gone:
        store.remove_record(layout.store, "assets", aid)
        run.records.pop(aid)
    templates = {item.data[0] for item in run.items} if catalog.config(STAGE).template_mesh != "simplified" else set()
    for template in sorted(set(store.list_records(layout.store, TEMPLATES)) - templates):
        store.remove_record(layout.store, TEMPLATES, template)  # a template no asset deforms (as prepared) now
    keep = {layout.library_index, layout.library_index.with_suffix(".parquet")}
    for aid, attrs in run.records.items():
        keep |= outputs.owned(layout.store / "assets" / aid, attrs.get(outputs.FILES_ATTR))
    outputs.sweep(layout.assets, {Path(os.path.abspath(path)) for path in keep})
    return gone


def finish(catalog: Catalog, run: StageRun, seconds: float) -> dict[str, Any]:
    """Write the library index and the stage's manifest; returns its summary."""
    layout = catalog.layout
    removed = remove_unwanted(catalog, run)
    ready = [aid for aid in run.ready if _files_whole(layout, aid, run.records[aid])]
    rows = [run.records[aid]["row"] for aid in ready]
    index_files = write_library_index(layout.library_index, rows) if rows else []
    if not rows:  # an index listing assets that are gone would be worse than none
        for path in (layout.library_index, layout.library_index.with_suffix(".parquet")):
            path.unlink(missing_ok=True)
    summary = {
        "catalog": catalog.name,
        "assets": len(run.items),
        **run.counts(),
        "index": [str(p) for p in index_files],
        "folder": str(layout.assets),
        "removed": removed,
        "self_intersecting": sum(bool(r["self_intersects"]) for r in rows),
        "indexed": len(rows),
        "clean": sum(bool(r.get("clean")) for r in rows),
        "clean_share": sum(bool(r.get("clean")) for r in rows) / len(rows) if rows else None,
        "full_indexed": sum(r.get("full_clean") is not None for r in rows),
        "full_clean": sum(bool(r.get("full_clean")) for r in rows),
        "mean_chamfer_l1": float(np.mean([r["chamfer_l1"] for r in rows])) if rows else None,
        # templates whose prepared mesh is not what template_mesh asked for, and why (the rows' template_note)
        "template_notes": sorted({f"{r['template']}: {r['template_note']}" for r in rows if r.get("template_note")}),
        "seconds": seconds,
    }
    AssetsManifest(
        ready=tuple(sorted(ready)),
        keys={aid: key for aid, key in run.keys.items() if aid in ready},
        index=tuple(summary["index"]),
        mean_chamfer_l1=summary["mean_chamfer_l1"],
        self_intersecting=summary["self_intersecting"],
        clean=summary["clean"],
        full_assets=summary["full_indexed"],
        full_clean=summary["full_clean"],
        last_run=now(),
        processed=summary["processed"],
        seconds=seconds,
    ).write(catalog.store_path)
    return summary


def plan_catalog(catalog: Catalog) -> tuple[list[Item], Context]:
    """The declaration's plan: `plan` on the catalog's current model."""
    return plan(catalog, ModelManifest.current(catalog.store_path, catalog.name))


def finish_stage(catalog: Catalog, run: StageRun, context: Context, seconds: float) -> dict[str, Any]:
    return finish(catalog, run, seconds)
