"""The report's 3D viewer: the data it embeds (meshes as base64 typed arrays in JSON) and its controls.

The viewer shows *views*, each a few *layers* over shared *meshes*:
- an asset: the template's mesh deformed into the target (its faces and canonical colours are the
  template's, shared), with the target as an overlay layer (template-over-target);
- a shape: the shape beside a reference template, both coloured by canonical coordinates (corresponding
  regions get the same colour), or by part labels (the shape's transferred from the template through the
  correspondence map, the template's own): the per-shape correspondence view;
- a file: a mesh or point cloud given by path or arrays (`ReportData.assets`).
Colour by canonical coordinates or by part label, overlay on or off, flat shading: the bar above the
canvas. Meshes over `ReportLimits.max_faces` faces are simplified for the page, and every per-vertex
array of the views that share them follows through the nearest original vertex.
"""

from __future__ import annotations

import html
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import InvalidMeshError
from pipeline.readers import read_geometry
from pipeline.report.data import ReportData, ReportLimits
from pipeline.report.tables import b64, empty

_DEFAULT_RGB = (150, 156, 166)  # shown for meshes that carry no colours
SIDE_GAP = 0.15  # unit-cube lengths between a shape and the template beside it


def section_viewer(data: ReportData, limits: ReportLimits) -> tuple[str, str, bool]:
    """The viewer's HTML, the embedded JSON, and whether anything made it in."""
    meshes: list[dict[str, Any]] = []
    views: list[dict[str, Any]] = []
    notes, problems = [], []
    if data.library:
        _library(data.library, limits, meshes, views)
    entries = list(data.assets)
    for entry in entries[: limits.max_assets]:
        name = str(entry.get("name") or Path(str(entry.get("path", "asset"))).stem)
        try:
            mesh = _file_mesh(name, entry, limits)
        except Exception as exc:  # one bad asset must not cost the whole report; the page names it
            problems.append(f"{name}: {exc}")
            continue
        meshes.append(mesh)
        views.append({"name": name, "kind": "file", "layers": [{"mesh": len(meshes) - 1}], "note": mesh.pop("note")})
    skipped = [str(a.get("name") or a.get("path")) for a in entries[limits.max_assets :]]
    if skipped:
        notes.append(
            f"Only the first {limits.max_assets} of {len(entries)} files are embedded; not shown: "
            + ", ".join(skipped)
            + "."
        )
    notes.append(
        f"Meshes over {limits.max_faces} faces are simplified and point clouds over {limits.max_points} "
        "points subsampled for the page; the asset files are full size."
    )
    note_html = "".join(f'<p class="note">{html.escape(n)}</p>' for n in notes)
    problem_html = ""
    if problems:
        items = "".join(f"<li>{html.escape(p)}</li>" for p in problems)
        problem_html = f"<p>Assets that could not be embedded:</p><ul>{items}</ul>"
    if not views:
        if not entries and not data.library:
            return empty("No assets for this run (the asset stage has not run)."), "", False
        return empty("None of the assets could be embedded.") + problem_html + note_html, "", False
    payload = {"meshes": meshes, "views": views, "label_names": list((data.library or {}).get("label_names", []))}
    return (
        _controls(views) + problem_html + note_html,
        json.dumps(payload, separators=(",", ":")).replace("<", "\\u003c"),
        True,
    )


def _controls(views: list[dict[str, Any]]) -> str:
    groups = {
        "asset": "Assets (template deformed into target)",
        "shape": "Shapes beside a template (correspondence)",
        "file": "Files",
    }
    options = []
    for kind, title in groups.items():
        members = [(k, v) for k, v in enumerate(views) if v["kind"] == kind]
        if members:
            inner = "".join(f'<option value="{k}">{html.escape(v["name"])}</option>' for k, v in members)
            options.append(f'<optgroup label="{html.escape(title)} ({len(members)})">{inner}</optgroup>')
    return (
        '<div id="viewer"><div class="viewer-bar">'
        f'<label>View <select class="viewer-select">{"".join(options)}</select></label>'
        '<label>Colour <select class="viewer-colour"><option value="canonical">canonical coordinates</option>'
        '<option value="labels">part labels</option></select></label>'
        '<label><input type="checkbox" class="viewer-overlay" checked> overlay the target</label>'
        '<label><input type="checkbox" class="viewer-flat"> flat shading</label>'
        '<span class="viewer-status">Loading the viewer...</span></div>'
        '<div class="viewer-info"></div><div class="viewer-legend"></div>'
        '<div class="viewer-canvas"></div></div>'
    )


def _library(library: Mapping[str, Any], limits: ReportLimits, meshes: list, views: list) -> None:
    index: dict[str, int] = {}
    nearest: dict[str, np.ndarray | None] = {}
    for sid, shape in library["shapes"].items():
        faces = np.asarray(shape["faces"], dtype=np.int64)
        verts = np.asarray(shape["vertices"], dtype=np.float64)
        keep, note = None, ""
        if len(faces) > limits.max_faces:
            verts, faces, keep = _simplify(verts, faces, limits.max_faces)
            note = f"simplified from {len(shape['faces'])} faces for the page"
        pick = (lambda a: a) if keep is None else (lambda a, k=keep: np.asarray(a)[k])
        meshes.append(_encode(verts, faces, pick(np.asarray(shape["colors"]))[:, :3], pick(shape["labels"]), note))
        index[sid], nearest[sid] = len(meshes) - 1, keep
    for view in library["views"]:
        template = view["template"]
        keep = nearest[template] if view["kind"] == "asset" else nearest[view["name"]]
        pick = (lambda a: np.asarray(a)) if keep is None else (lambda a, k=keep: np.asarray(a)[k])
        if view["kind"] == "asset":
            shared = index[template]
            mesh = {
                "positions": b64(pick(view["vertices"]).astype("<f4")),
                "faces_of": shared,
                "colors_of": shared,
                "labels": b64(pick(view["labels"]).astype("<i2")),
                "n_vertices": meshes[shared]["n_vertices"],
                "n_faces": meshes[shared]["n_faces"],
            }
            meshes.append(mesh)
            layers = [{"mesh": len(meshes) - 1}, {"mesh": index[view["target"]], "role": "overlay"}]
            info = f"{template} deformed into {view['target']}"
        else:
            shape, ref = library["shapes"][view["name"]], library["shapes"][template]
            dx = float(np.max(shape["vertices"][:, 0]) - np.min(ref["vertices"][:, 0])) + SIDE_GAP
            layers = [
                {"mesh": index[view["name"]], "labels": b64(pick(view["labels"]).astype("<i2"))},
                {"mesh": index[template], "offset": [dx, 0.0, 0.0]},
            ]
            info = f"{view['name']} (left) beside the template {template} (right); same colour, corresponding point"
        views.append({"name": view["name"], "kind": view["kind"], "layers": layers, "info": info, "note": ""})


def _encode(verts, faces, colors, labels=None, note: str = "") -> dict[str, Any]:
    return {
        "n_vertices": int(len(verts)),
        "n_faces": 0 if faces is None else int(len(faces)),
        "positions": b64(np.asarray(verts).astype("<f4")),
        "faces": None if faces is None else b64(np.asarray(faces).astype("<u4")),
        "colors": b64(np.asarray(colors, dtype=np.uint8)),
        "labels": None if labels is None else b64(np.asarray(labels).astype("<i2")),
        "note": note,
    }


def _file_mesh(name: str, entry: Mapping[str, Any], limits: ReportLimits) -> dict[str, Any]:
    """One mesh given by path or arrays, checked, with uint8 RGB colours (grey when it has none)."""
    if "vertices" in entry:
        verts = np.asarray(entry["vertices"], dtype=np.float64)
        faces = None if entry.get("faces") is None else np.asarray(entry["faces"], dtype=np.int64)
        colors = None if entry.get("colors") is None else np.asarray(entry["colors"])
        source = name
    elif entry.get("path"):
        source = str(entry["path"])
        geom = read_geometry(Path(source), colors=True)
        verts, faces, colors = geom.vertices, (geom.faces if len(geom.faces) else None), geom.colors
    else:
        raise ValueError("entry has neither 'path' nor 'vertices'")
    if verts.ndim != 2 or verts.shape[1] != 3 or len(verts) == 0:
        raise InvalidMeshError(source, f"vertices must be a non-empty (V, 3) array, got {verts.shape}")
    if not np.isfinite(verts).all():
        raise InvalidMeshError(source, "non-finite vertex coordinates")
    if faces is not None and len(faces) == 0:
        faces = None
    if faces is not None and (faces.ndim != 2 or faces.shape[1] != 3 or faces.min() < 0 or faces.max() >= len(verts)):
        raise InvalidMeshError(source, f"faces must be (F, 3) indices below {len(verts)}")
    colors = np.tile(np.array(_DEFAULT_RGB, np.uint8), (len(verts), 1)) if colors is None else np.asarray(colors)
    if colors.shape[0] != len(verts) or colors.ndim != 2 or colors.shape[1] not in (3, 4):
        raise InvalidMeshError(source, f"colors must be (V, 3|4) for V={len(verts)}, got {colors.shape}")
    if colors.dtype.kind == "f":
        colors = np.round(np.clip(colors, 0, 1) * 255)
    colors = colors[:, :3].astype(np.uint8)
    note = ""
    if faces is not None and len(faces) > limits.max_faces:
        n0 = len(faces)
        verts, faces, keep = _simplify(verts, faces, limits.max_faces)
        colors, note = colors[keep], f"simplified from {n0} faces for the page"
    elif faces is None and len(verts) > limits.max_points:
        n0 = len(verts)
        keep = np.sort(np.random.default_rng(0).choice(n0, limits.max_points, replace=False))
        verts, colors = verts[keep], colors[keep]
        note = f"{limits.max_points} of {n0} points shown"
    return _encode(verts, faces, colors, None, note)


def _simplify(verts: np.ndarray, faces: np.ndarray, max_faces: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quadric simplification to about max_faces -> (vertices, faces, nearest original vertex of each)."""
    import fast_simplification
    from scipy.spatial import cKDTree

    reduction = 1.0 - max_faces / len(faces)
    v2, f2 = fast_simplification.simplify(verts.astype(np.float32), faces.astype(np.int32), reduction)
    v2, f2 = np.asarray(v2, np.float64), np.asarray(f2, np.int64)
    if len(f2) > max_faces:  # the simplifier may stop a little short of its target
        f2 = f2[np.sort(np.random.default_rng(0).choice(len(f2), max_faces, replace=False))]
    _, nearest = cKDTree(verts).query(v2)
    return v2, f2, nearest
