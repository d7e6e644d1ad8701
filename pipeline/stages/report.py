"""Stage `report`: one HTML page about a catalog's outputs, next to them, with its data files beside it.

`build_report_data` (pure apart from reading the store) gathers the latent space in 2D (PCA, the hub at
the origin), the training and validation curves, correspondence renderings (shapes coloured by canonical
coordinates), the SMS, reconstruction and pose-interpolation tables and plot when those have run, the
correspondence error against ground truth when `correspondence.json` exists, the failures, links to the
files (relative to the page), the whole asset library as a table, and for the 3D viewer every asset (with
its target, for the overlay) and every shape beside a reference template (the per-shape correspondence
view); `pipeline.report.write_report` writes the page and, in `report_data/`, the table's rows and the
viewer's meshes, which the page loads on demand (it stays small at any catalog size). The page is keyed
by the stage manifests, the failures and the embedded files: an unchanged catalog rewrites nothing.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import outputs, store
from pipeline.assets import canonical_colors, read_library_index
from pipeline.assets.quality import QA_COLUMNS
from pipeline.catalog import Catalog
from pipeline.errors import StoreError
from pipeline.files import content_key, read_json
from pipeline.records import (
    AssetsManifest,
    CanonicalManifest,
    CorrespondManifest,
    Manifest,
    ModelManifest,
    ReportManifest,
    load_latent_table,
)
from pipeline.report import (
    ReportData,
    explained_share_2d,
    pca_2d,
    render_colored_points_png,
    report_files,
    write_report,
)
from pipeline.stages.base import now
from pipeline.stages.correspond import vertex_labels_from_faces

STAGE = "report"
RENDERED_SHAPES = 4
ASSET_COLUMNS = (*QA_COLUMNS, "n_vertices", "label_agreement_with_template")


def embedded_tables(catalog: Catalog) -> list[tuple[str, Path]]:
    """(title, file) of the Markdown tables other stages and experiments leave for the report."""
    layout = catalog.layout
    return [
        ("Semantic Matching Score", layout.sms_table),
        ("Reconstruction from sparse noisy points", layout.reconstruction.table),
        ("Pose interpolation: enclosed volume ratio", layout.pose.table),
    ]


def _text(path: Path) -> str | None:
    return path.read_text() if path.is_file() else None


def report_key(catalog: Catalog, manifests: dict[str, Manifest | None]) -> str:
    """The page's cache key: what it shows, less the timings that change on every run, and which of the
    files it may link are there (a file gone is a link gone). The manifests as stored (their files named
    relative to the store), so that a data root moved or renamed whole keeps its page."""
    volatile = ("last_run", "seconds", "processed")
    stored = {s: m.stored(catalog.store_path) if m else {} for s, m in manifests.items()}
    shown = {s: {k: v for k, v in m.items() if k not in volatile} for s, m in stored.items()}
    failures = [asdict(f) for f in store.list_failures(catalog.store_path)]
    embedded = [_text(path) for _, path in embedded_tables(catalog)] + [_text(catalog.layout.correspondence_error)]
    runs = _href(catalog, catalog.layout.runs)  # there from the end of the first run on: no reason to redo it
    present = [href for _, href in _links(catalog, manifests.get("train")) if href != runs]
    present += [href for row in _asset_rows(catalog, manifests.get("assets")) for href in row["files"].values()]
    return content_key(STAGE, shown, failures, embedded, present)


def page_problem(catalog: Catalog, previous: ReportManifest | None, key: str) -> str | None:
    """None when the page on disk is the one for `key` and every file it was written with is whole; else
    why it is (re)written, naming the file."""
    page = catalog.layout.report_page
    if previous is None or not page.is_file():
        return f"{page}: not written yet"
    if previous.key != key:
        return "what it shows changed"
    return outputs.problem(catalog.layout.reports, previous.files)


def write_page(
    catalog: Catalog, manifests: dict[str, Manifest | None], key: str, run: dict[str, dict] | None = None
) -> ReportManifest:
    """Write the page (its data files beside it, and its renderings) and return its manifest: the key and
    the ledger of its files. Data files of an earlier page and renderings of shapes it no longer shows are
    removed."""
    layout = catalog.layout
    data = build_report_data(catalog, manifests, run)
    write_report(layout.report_page, data)
    files = [*report_files(layout.report_page), *(path for _, path in data.images)]
    outputs.sweep(layout.rendering("x").parent, {Path(os.path.abspath(path)) for _, path in data.images})
    ledger = outputs.ledger(layout.reports, files)
    return ReportManifest(key=key, report=str(layout.report_page), last_run=now(), files=ledger)


def _stage_rows(manifests: dict[str, Manifest | None]) -> list[dict[str, Any]]:
    return [
        {
            "stage": stage,
            "state": "completed" if m else "not run",
            "last run": m.last_run if m else "",
            "items ready": len(m.ready) if m else 0,
            "computed last run": m.processed if m else "",
            "seconds": round(m.seconds, 1) if m else "",
        }
        for stage, m in manifests.items()
    ]


def _renderings(catalog: Catalog, shape_ids: Sequence[str]) -> list[tuple[str, Path]]:
    images = []
    for sid in shape_ids[:RENDERED_SHAPES]:
        shape, _ = store.read_record(catalog.store_path, "shapes", sid, ["surface_points"])
        canonical, _ = store.read_record(catalog.store_path, "canonical", sid, ["surface_canonical"])
        # Shapes are y-up; matplotlib's 3D axes are z-up: show (x, z, y) so that chairs stand.
        path = render_colored_points_png(
            shape["surface_points"][:6000][:, [0, 2, 1]],
            canonical_colors(canonical["surface_canonical"][:6000]),
            catalog.layout.rendering(sid),
            title=sid,
        )
        images.append((f"{sid}: surface coloured by canonical coordinates (RGB = xyz at the hub)", path))
    return images


def _model_section(data: ReportData, model: ModelManifest) -> dict[str, Any]:
    table = load_latent_table(Path(model.latent_table))
    ids = sorted(table)
    matrix = np.stack([table[sid] for sid in ids])
    data.latents_2d, data.latent_ids = pca_2d(matrix), ids
    share = explained_share_2d(matrix)
    data.latent_note = f"The two axes hold {share[0]:.0%} and {share[1]:.0%} of the latent table's squared norm."
    history = model.history
    curves = {}
    if history.get("loss_history"):
        curves["training loss (Chamfer through the hub)"] = list(enumerate(history["loss_history"], 1))
    val = [(v["step"], v["chamfer"]) for v in history.get("val_history", []) if "chamfer" in v]
    if val:
        curves["validation Chamfer (held-out pairs)"] = val
    data.loss_curves = curves or None
    best = history.get("best") or {}
    return {"preset": model.preset, "checkpoint": model.checkpoint, "best held-out": best or "-"}


def _href(catalog: Catalog, path: Path) -> str:
    """`path` relative to the report page (links keep working when the data root moves whole)."""
    return os.path.relpath(path, catalog.layout.report_page.parent)


def _links(catalog: Catalog, model: Manifest | None) -> list[tuple[str, str]]:
    """(label, href) of the outputs that exist, for the page's file list."""
    layout = catalog.layout
    files = [
        ("Zarr store", layout.store),
        ("asset index (CSV)", layout.library_index),
        ("asset index (Parquet)", layout.library_index.with_suffix(".parquet")),
        ("SMS table (Markdown)", layout.sms_table),
        ("SMS (JSON)", layout.sms_json),
        ("correspondence error (JSON)", layout.correspondence_error),
        ("pipeline run records", layout.runs),
    ]
    if isinstance(model, ModelManifest):
        files += [("best checkpoint", Path(model.checkpoint)), ("latent table", Path(model.latent_table))]
    return [(label, _href(catalog, path)) for label, path in files if path.exists()]


def _mesh(store_path: Path, sid: str) -> dict[str, np.ndarray]:
    """A shape for the viewer: its mesh, canonical vertex colours and vertex labels."""
    shape, _ = store.read_record(store_path, "shapes", sid, ["vertices", "faces", "face_labels"])
    canonical, _ = store.read_record(store_path, "canonical", sid, ["vertices_canonical"])
    labels = vertex_labels_from_faces(shape["faces"], shape["face_labels"], len(shape["vertices"]))
    colors = canonical_colors(canonical["vertices_canonical"])
    return {"vertices": shape["vertices"], "faces": shape["faces"], "colors": colors, "labels": labels}


def _asset_rows(catalog: Catalog, assets: Manifest | None) -> list[dict[str, Any]]:
    """The library index's rows, each with "files": {format: href} of its PLY and GLB files that are there."""
    layout = catalog.layout
    if not (isinstance(assets, AssetsManifest) and assets.index and layout.library_index.is_file()):
        return []
    rows = read_library_index(layout.library_index)
    for r in rows:
        paths = {fmt: layout.assets / r[f"file_{fmt}"] for fmt in ("ply", "glb") if r[f"file_{fmt}"]}
        r["files"] = {fmt: _href(catalog, path) for fmt, path in paths.items() if path.is_file()}
    return rows


def _library_section(catalog: Catalog, data: ReportData, assets: Manifest | None, correspond: Manifest | None) -> None:
    """The asset table (every asset, links relative to the page) and the viewer's library: every asset,
    its target, and every corresponded shape beside its reference template."""
    rows = _asset_rows(catalog, assets)
    has_index = isinstance(assets, AssetsManifest) and assets.index and catalog.layout.library_index.is_file()
    data.asset_table = (
        [{**{k: r.get(k) for k in ASSET_COLUMNS}, "files": r["files"]} for r in rows] if has_index else None
    )
    store_path, shapes, views = catalog.store_path, {}, []

    def add(view: dict[str, Any], *shape_ids: str) -> None:
        try:
            for sid in shape_ids:
                shapes.setdefault(sid, _mesh(store_path, sid))
        except StoreError:
            return  # a record gone since its stage ran: the view is left out, the page still renders
        views.append(view)

    for r in rows:
        with contextlib.suppress(StoreError):
            # an asset of a prepared (remeshed) template has its own faces: that mesh stands for its template
            own = r.get("template_mesh") not in (None, "simplified")
            names = ["vertices", "labels"] + (["faces", "canonical"] if own else [])
            arrays, _ = store.read_record(store_path, "assets", r["asset_id"], names)
            template = f"{r['template']} ({r['template_mesh']} mesh)" if own else r["template"]
            if own and template not in shapes:
                colors = canonical_colors(arrays["canonical"])
                shapes[template] = {**{k: arrays[k] for k in ("vertices", "faces", "labels")}, "colors": colors}
            add(
                {
                    "kind": "asset",
                    "name": r["asset_id"],
                    "template": template,
                    "target": r["target"],
                    "vertices": arrays["vertices"],
                    "labels": arrays["labels"],
                },
                *([] if own else [template]),
                r["target"],
            )
    if isinstance(correspond, CorrespondManifest):
        for sid in correspond.ready:
            template = next((t for t in correspond.templates if t != sid), None)
            with contextlib.suppress(StoreError):
                maps, _ = store.read_record(store_path, "correspondence", sid, [f"{template}__vertex_labels"])
                add(
                    {"kind": "shape", "name": sid, "template": template, "labels": maps[f"{template}__vertex_labels"]},
                    sid,
                    template,
                )
    if views:
        data.library = {"shapes": shapes, "views": views, "label_names": list(catalog.label_names)}


def correspondence_error_markdown(catalog: Catalog) -> str | None:
    """The correspondence error against ground truth as a Markdown table, when the catalog has it."""
    record = read_json(catalog.layout.correspondence_error)
    if not isinstance(record, dict):
        return None
    lines = ["| map | mean error | " + " | ".join(f"within {float(t):.0%}" for t in _thresholds(record)) + " |"]
    lines.append("|---" * (2 + len(_thresholds(record))) + "|")
    for method, values in record.items():
        within = values.get("within", {})
        cells = [f"{within.get(t, float('nan')):.3f}" for t in _thresholds(record)]
        lines.append(f"| {method} | {values.get('mean_error', float('nan')):.4f} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _thresholds(record: dict[str, Any]) -> list[str]:
    return sorted({t for v in record.values() if isinstance(v, dict) for t in v.get("within", {})}, key=float)


def build_report_data(
    catalog: Catalog, manifests: dict[str, Manifest | None], run: dict[str, dict] | None = None
) -> ReportData:
    """What the page shows, from the stage manifests (in stage order) and this run's summaries."""
    data = ReportData(title=f"ShapeFlow report: {catalog.name}", catalog=catalog.name)
    info: dict[str, Any] = {"generated": now(), "store": str(catalog.store_path), "stages": _stage_rows(manifests)}
    data.links = _links(catalog, manifests.get("train"))
    if run:
        info["this run"] = {s: "did work" if r.get("did_work") else "nothing to do" for s, r in run.items()}
    model = manifests.get("train")
    if isinstance(model, ModelManifest):
        info["model"] = _model_section(data, model)
    assets = manifests.get("assets")
    if isinstance(assets, AssetsManifest) and assets.ready and assets.clean is not None:  # None: not measured
        n = len(assets.ready)
        info["asset library"] = (
            f"{assets.clean} of {n} assets clean ({assets.clean / n:.0%}: not self-intersecting, closed where "
            f"the template is); {assets.self_intersecting} self-intersecting"
            + (f"; at full resolution {assets.full_clean} of {assets.full_assets} clean" if assets.full_assets else "")
        )
    canonical = manifests.get("canonicalize")
    if isinstance(canonical, CanonicalManifest) and canonical.ready:
        trip = {"mean": canonical.round_trip_mean, "max": canonical.round_trip_max}
        info["round trip |Phi_0i(Phi_i0(x)) - x|"] = trip
        data.images = _renderings(catalog, canonical.ready)
    tables: list[tuple[str, Any]] = [(t, text) for t, path in embedded_tables(catalog) if (text := _text(path))]
    _library_section(catalog, data, manifests.get("assets"), manifests.get("correspond"))
    data.tables = tables
    record = read_json(catalog.layout.correspondence_error)
    data.correspondence_error = record if isinstance(record, dict) else None
    plot = catalog.layout.pose.plot
    data.volume_plot_png = plot if plot.is_file() else None
    data.failures = [asdict(f) for f in store.list_failures(catalog.store_path)]
    data.run_info = info
    return data
