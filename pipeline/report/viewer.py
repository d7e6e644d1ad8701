"""The report's 3D viewer: its data as files beside the page, loaded on demand, and its controls.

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

Nothing of this is inside report.html, so that the page keeps its size at any catalog size: the meshes
(typed arrays in base64) are packed in order into bundles of about `ReportLimits.bundle_bytes` (`meshes_NNNN.js`) and
the views listed `VIEWS_PER_PAGE` to an index page (`views_NNNN.js`, each view naming the bundles it
needs), classic scripts that hand their data to `ShapeFlowData.put` (a page opened from file:// may load a
sibling script, not fetch() it); the viewer loads a view's page and bundles when it is shown.
"""

from __future__ import annotations

import html
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import InvalidMeshError
from pipeline.readers import read_geometry
from pipeline.report.data import ReportData, ReportLimits
from pipeline.report.tables import b64, data_script, empty

_DEFAULT_RGB = (150, 156, 166)  # shown for meshes that carry no colours
SIDE_GAP = 0.15  # unit-cube lengths between a shape and the template beside it
VIEWS_PER_PAGE = 200  # views per index page (views_NNNN.js): the viewer's list shows one page at a time
MAX_NAMED_PROBLEMS = 50  # assets that could not be shown, named in the page (the rest counted)


@dataclass
class ViewerData:
    """The viewer's HTML, its settings for the page (a small JSON document: counts, names of the data
    files), and the data files (name in the data folder -> its text); `html` alone when nothing is shown."""

    html: str
    config: dict[str, Any] = field(default_factory=dict)
    files: dict[str, str] = field(default_factory=dict)
    view_of: dict[str, int] = field(default_factory=dict)
    """{view name: its index} of the asset views, for the asset table's "view" buttons."""


class _Bundles:
    """Meshes appended in order and packed into bundles of about `limit` bytes of text each."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.meshes: list[dict[str, Any]] = []  # every mesh's counts (what views read of a shared mesh)
        self.bundle_of: list[int] = []
        self.files: dict[str, str] = {}
        self._open: dict[str, Any] = {}
        self._bytes = 0

    def add(self, mesh: dict[str, Any]) -> int:
        index = len(self.meshes)
        self.meshes.append({"n_vertices": mesh["n_vertices"], "n_faces": mesh["n_faces"]})
        self.bundle_of.append(len(self.files))
        self._open[str(index)] = mesh
        self._bytes += sum(len(v) for v in mesh.values() if isinstance(v, str))
        if self._bytes >= self.limit:
            self.close()
        return index

    def close(self) -> None:
        if self._open:
            name = f"meshes_{len(self.files):04d}"
            self.files[f"{name}.js"] = data_script(name, {"meshes": self._open})
            self._open, self._bytes = {}, 0

    def needed(self, view: dict[str, Any], shared: dict[int, list[int]]) -> list[int]:
        """The bundles a view's layers need (their meshes and the meshes those share arrays with)."""
        ids = {layer["mesh"] for layer in view["layers"]}
        ids |= {d for i in list(ids) for d in shared.get(i, [])}
        return sorted({self.bundle_of[i] for i in ids})


def section_viewer(data: ReportData, limits: ReportLimits) -> ViewerData:
    """The viewer's HTML, its settings and data files; `html` alone (an empty note) when nothing is shown."""
    bundles = _Bundles(limits.bundle_bytes)
    shared: dict[int, list[int]] = {}  # mesh -> the meshes whose arrays it shares
    views: list[dict[str, Any]] = []
    notes, problems = [], []
    if data.library:
        _library(data.library, limits, bundles, shared, views)
    entries = list(data.assets)
    for entry in entries[: limits.max_assets]:
        name = str(entry.get("name") or Path(str(entry.get("path", "asset"))).stem)
        try:
            mesh = _file_mesh(name, entry, limits)
        except Exception as exc:  # one bad asset must not cost the whole report; the page names it
            problems.append(f"{name}: {exc}")
            continue
        note = mesh.pop("note")
        views.append({"name": name, "kind": "file", "layers": [{"mesh": bundles.add(mesh)}], "note": note})
    bundles.close()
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
        items = "".join(f"<li>{html.escape(p)}</li>" for p in problems[:MAX_NAMED_PROBLEMS])
        more = len(problems) - MAX_NAMED_PROBLEMS
        items += f"<li>and {more} more</li>" if more > 0 else ""
        problem_html = f"<p>Assets that could not be embedded ({len(problems)}):</p><ul>{items}</ul>"
    if not views:
        if not entries and not data.library:
            return ViewerData(empty("No assets for this run (the asset stage has not run)."))
        return ViewerData(empty("None of the assets could be embedded.") + problem_html + note_html)
    files = dict(bundles.files)
    for first in range(0, len(views), VIEWS_PER_PAGE):
        name = f"views_{first // VIEWS_PER_PAGE:04d}"
        page = [{**v, "files": bundles.needed(v, shared)} for v in views[first : first + VIEWS_PER_PAGE]]
        files[f"{name}.js"] = data_script(name, {"views": page})
    groups = {kind: sum(v["kind"] == kind for v in views) for kind in ("asset", "shape", "file")}
    config = {
        "count": len(views),
        "per_page": VIEWS_PER_PAGE,
        "groups": groups,
        "label_names": list((data.library or {}).get("label_names", [])),
    }
    view_of = {v["name"]: k for k, v in enumerate(views) if v["kind"] == "asset"}
    return ViewerData(_controls(groups) + problem_html + note_html, config, files, view_of)


def _controls(groups: Mapping[str, int]) -> str:
    titles = {
        "asset": "assets (template deformed into target)",
        "shape": "shapes beside a template (correspondence)",
        "file": "files",
    }
    counts = ", ".join(f"{n} {titles[kind]}" for kind, n in groups.items() if n)
    return (
        '<div id="viewer"><div class="viewer-bar">'
        '<label>View <select class="viewer-select"></select></label>'
        '<button type="button" class="viewer-prev" title="the previous views">&lsaquo;</button>'
        '<span class="viewer-page"></span>'
        '<button type="button" class="viewer-next" title="the next views">&rsaquo;</button> '
        '<label>Colour <select class="viewer-colour"><option value="canonical">canonical coordinates</option>'
        '<option value="labels">part labels</option></select></label>'
        '<label><input type="checkbox" class="viewer-overlay" checked> overlay the target</label>'
        '<label><input type="checkbox" class="viewer-flat"> flat shading</label>'
        '<span class="viewer-status">Loading the viewer...</span></div>'
        f'<p class="note viewer-counts">{html.escape(counts)}; each view is loaded when it is shown.</p>'
        '<div class="viewer-info"></div><div class="viewer-legend"></div>'
        '<div class="viewer-canvas"></div></div>'
    )


def _library(
    library: Mapping[str, Any], limits: ReportLimits, bundles: _Bundles, shared: dict[int, list[int]], views: list
) -> None:
    """Every shape's mesh, then each view's own arrays as a mesh sharing the rest with its shape's: an
    asset's deformed vertices and labels (the template's faces and colours), a shape's transferred labels."""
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
        mesh = _encode(verts, faces, pick(np.asarray(shape["colors"]))[:, :3], pick(shape["labels"]), note)
        index[sid], nearest[sid] = bundles.add(mesh), keep
    for view in library["views"]:
        template = view["template"]
        own = template if view["kind"] == "asset" else view["name"]
        keep, base = nearest[own], index[own]
        pick = (lambda a: np.asarray(a)) if keep is None else (lambda a, k=keep: np.asarray(a)[k])
        counts = bundles.meshes[base]
        mesh = {"faces_of": base, "colors_of": base, "labels": b64(pick(view["labels"]).astype("<i2")), **counts}
        if view["kind"] == "asset":
            mesh["positions"] = b64(pick(view["vertices"]).astype("<f4"))
            layers = [{"mesh": bundles.add(mesh)}, {"mesh": index[view["target"]], "role": "overlay"}]
            info = f"{template} deformed into {view['target']}"
        else:
            shape, ref = library["shapes"][view["name"]], library["shapes"][template]
            dx = float(np.max(shape["vertices"][:, 0]) - np.min(ref["vertices"][:, 0])) + SIDE_GAP
            mesh["positions_of"] = base
            layers = [{"mesh": bundles.add(mesh)}, {"mesh": index[template], "offset": [dx, 0.0, 0.0]}]
            info = f"{view['name']} (left) beside the template {template} (right); same colour, corresponding point"
        shared[layers[0]["mesh"]] = [base]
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
