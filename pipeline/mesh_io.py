"""A catalog's mesh files and their part labels, with a clear error for every bad file.

``load_mesh_file`` returns a ``RawShape`` (vertices, triangles, optional per-face labels) or raises
``InvalidMeshError(path, reason)``. The file itself is read by ``pipeline.readers`` (the reader registry);
this module checks what a pipeline shape needs (finite, indices in range, a face budget, no vertex a corner
of more than ``MAX_POLYGON_VERTICES`` triangles: the fan of one huge polygon, whatever the format) and reads the
labels beside it (per-face ``.seg`` or per-vertex ``.json``), which refer to the file's own order.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.errors import InvalidMeshError
from pipeline.readers import DEFAULT_MAX_BYTES, MAX_POLYGON_VERTICES, MESH_SUFFIXES, read_mesh

__all__ = [
    "RawShape",
    "MESH_SUFFIXES",
    "LABEL_SUFFIXES",
    "DEFAULT_MAX_FACES",
    "load_mesh_file",
    "find_label_file",
    "read_face_labels",
]

LABEL_SUFFIXES = (".seg", ".json")
DEFAULT_MAX_FACES = 5_000_000
# What a vertex listed under two parts of a per-vertex (.json) label file gets: the part listed first in
# the file, the one listed last, or the shape fails. Real segmentations overlap at part borders.
LABEL_OVERLAP_RULES = ("first", "last", "error")


@dataclass
class RawShape:
    """A triangle mesh as it came from its source, before any repair."""

    source: str  # file path, or "procedural:chair/7?seed=0"
    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int64
    face_labels: np.ndarray | None  # (F,) int32 label ids, -1 = unlabelled; None = no labels
    metadata: dict = field(default_factory=dict)  # JSON-able


def find_label_file(mesh_path: Path) -> Path | None:
    """The label file beside a mesh: ``NAME.seg`` if present, else ``NAME.json``, else None."""
    mesh_path = Path(mesh_path)
    for suffix in LABEL_SUFFIXES:
        candidate = mesh_path.with_suffix(suffix)
        if candidate.is_file():
            return candidate
    return None


# --------------------------------------------------------------------------------------------
# Labels
# --------------------------------------------------------------------------------------------


def read_face_labels(
    label_path: Path,
    faces: np.ndarray,
    n_vertices: int,
    label_names: list[str] | None = None,
    polygon_of_face: np.ndarray | None = None,
    overlap: str = "first",
) -> tuple[np.ndarray, int]:
    """(per-face label ids (F,) int32, vertices listed under two parts) from a ``.seg`` or ``.json`` file.

    ``.seg``: one integer per line, one line per face (per triangle, or per polygon of the file
    when ``polygon_of_face`` maps triangles to polygons); -1 = unlabelled; ids must be below
    ``len(label_names)`` when names are given. ``.json``: ``{label_name: [vertex ids]}``; a face takes
    the most frequent label of its labelled vertices (ties: the lower id; none: -1); names map to
    ids by their position in ``label_names``; a vertex listed under two parts is resolved by ``overlap``
    (`LABEL_OVERLAP_RULES`). Every problem raises InvalidMeshError naming the label file.
    """
    label_path = Path(label_path)
    src = str(label_path)
    try:
        text = label_path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise InvalidMeshError(src, f"cannot read label file: {exc}") from exc
    suffix = label_path.suffix.lower()
    if suffix == ".seg":
        return _seg_face_labels(src, text, len(faces), label_names, polygon_of_face), 0
    if suffix == ".json":
        if label_names is None:
            raise InvalidMeshError(src, "a JSON label file needs the catalog's label names to map names to ids")
        vertex_labels, overlapping = _json_vertex_labels(src, _json_parts(src, text), n_vertices, label_names, overlap)
        return _majority_face_labels(vertex_labels[faces], len(label_names)), overlapping
    raise InvalidMeshError(src, f"unknown label file type {suffix!r}; expected one of {LABEL_SUFFIXES}")


def _seg_face_labels(
    src: str, text: str, n_faces: int, label_names: list[str] | None, polygon_of_face: np.ndarray | None
) -> np.ndarray:
    """A ``.seg`` file's label ids (F,) int32: one line per triangle, or per polygon of the mesh file."""
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    try:
        values = np.asarray([int(ln) for ln in lines], dtype=np.int64)
    except ValueError:
        raise InvalidMeshError(src, "label file has a line that is not an integer") from None
    n_poly = int(polygon_of_face.max()) + 1 if polygon_of_face is not None and len(polygon_of_face) else None
    if len(values) == n_faces:
        labels = values
    elif n_poly is not None and len(values) == n_poly:
        labels = values[polygon_of_face]
    else:
        expect = f"{n_faces} triangles" + (f" or {n_poly} polygons" if n_poly not in (None, n_faces) else "")
        raise InvalidMeshError(src, f"label file has {len(values)} lines but the mesh has {expect}")
    if len(labels) and labels.min() < -1:
        raise InvalidMeshError(src, f"label id {int(labels.min())} is negative (only -1 = unlabelled allowed)")
    if label_names is not None and len(labels) and labels.max() >= len(label_names):
        raise InvalidMeshError(
            src,
            f"label id {int(labels.max())} has no name ({len(label_names)} label names: {label_names})",
        )
    return labels.astype(np.int32)


def _json_parts(src: str, text: str) -> dict:
    """A ``.json`` label file's {label_name: [vertex ids]}."""
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InvalidMeshError(src, f"label file is not valid JSON: {exc}") from exc
    if not isinstance(data, dict):
        raise InvalidMeshError(src, "label file must be a JSON object {label_name: [vertex ids]}")
    return data


def _json_vertex_labels(
    src: str, data: dict, n_vertices: int, label_names: list[str], overlap: str
) -> tuple[np.ndarray, int]:
    """(each vertex's label id (V,), -1 for none; how many vertices are listed under two parts), a vertex
    listed twice resolved by ``overlap``."""
    vertex_labels = np.full(n_vertices, -1, dtype=np.int64)
    overlapping = np.zeros(n_vertices, dtype=bool)
    for name, ids in data.items():
        if name not in label_names:
            raise InvalidMeshError(src, f"unknown label {name!r}; label names: {label_names}")
        if not isinstance(ids, list) or not all(isinstance(i, int) and not isinstance(i, bool) for i in ids):
            raise InvalidMeshError(src, f"label {name!r} must map to a list of integer vertex ids")
        arr = np.asarray(ids, dtype=np.int64)
        if len(arr) and (arr.min() < 0 or arr.max() >= n_vertices):
            bad = int(arr.min()) if arr.min() < 0 else int(arr.max())
            raise InvalidMeshError(src, f"label {name!r}: vertex id {bad} out of range for {n_vertices} vertices")
        lid = label_names.index(name)
        taken = (vertex_labels[arr] != -1) & (vertex_labels[arr] != lid)
        if taken.any() and overlap == "error":
            other = label_names[int(vertex_labels[arr[taken][0]])]
            raise InvalidMeshError(
                src,
                f"vertex {int(arr[taken][0])} is listed under {other!r} and {name!r} "
                "(label_overlap: error; first or last resolve overlaps)",
            )
        overlapping[arr[taken]] = True
        vertex_labels[arr[~taken] if overlap == "first" else arr] = lid
    return vertex_labels, int(overlapping.sum())


def _majority_face_labels(corner_labels: np.ndarray, n_labels: int) -> np.ndarray:
    """Most frequent non-negative label among a face's corners (ties: lower id; none: -1)."""
    n = len(corner_labels)
    tally = np.zeros((n, n_labels + 1), dtype=np.int64)
    np.add.at(tally, (np.repeat(np.arange(n), 3), corner_labels.reshape(-1) + 1), 1)
    best = np.argmax(tally[:, 1:], axis=1)
    none = tally[:, 1:].max(axis=1) == 0
    return np.where(none, -1, best).astype(np.int32)


# --------------------------------------------------------------------------------------------
# Entry point
# --------------------------------------------------------------------------------------------


def load_mesh_file(
    path: Path,
    label_path: Path | None = None,
    label_names: list[str] | None = None,
    max_faces: int = DEFAULT_MAX_FACES,
    max_bytes: int = DEFAULT_MAX_BYTES,
    label_overlap: str = "first",
) -> RawShape:
    """Read a triangle mesh (and optionally its part labels) from a file.

    Scenes (several geometries, e.g. GLB) are concatenated with their node transforms applied;
    polygons are fan-triangulated. Raises InvalidMeshError(path, reason) when the file is missing,
    empty, too large, of unknown format, unreadable or corrupt, holds no triangles (a point cloud,
    a text file), has non-finite coordinates or a face index out of range, or has more than
    ``max_faces`` triangles (counted before the parse where the format allows); label file problems raise
    InvalidMeshError naming the label file. ``metadata["label_overlaps"]``: vertices that a per-vertex
    label file listed under two parts, resolved by ``label_overlap``.
    """
    path = Path(path)
    src = str(path)
    geom = read_mesh(path, max_bytes=max_bytes, max_faces=max_faces)
    vertices, faces, polygon_of_face = geom.vertices, geom.faces, geom.polygon_of_face
    if len(faces) > max_faces:
        raise InvalidMeshError(src, f"mesh is too large ({len(faces)} faces > limit {max_faces})")
    bad = ~np.isfinite(vertices).all(axis=1)
    if bad.any():
        raise InvalidMeshError(
            src, f"{int(bad.sum())} vertices have non-finite coordinates (first: {int(np.argmax(bad))})"
        )
    if faces.min() < 0 or faces.max() >= len(vertices):
        worst = int(faces.min()) if faces.min() < 0 else int(faces.max())
        raise InvalidMeshError(src, f"face index {worst} out of range for {len(vertices)} vertices")
    corners = np.bincount(faces.ravel(), minlength=len(vertices))
    if corners.max() > MAX_POLYGON_VERTICES:  # the repair of so many slivers around one vertex is unbounded
        k = int(np.argmax(corners))
        raise InvalidMeshError(
            src,
            f"vertex {k} is a corner of {int(corners[k])} triangles (more than {MAX_POLYGON_VERTICES}): the fan of "
            "one polygon of that many vertices? triangulate the mesh first (in a mesh editor)",
        )

    face_labels = None
    metadata = {"format": path.suffix.lower().lstrip("."), "file_bytes": int(path.stat().st_size)}
    if label_path is not None:
        face_labels, overlaps = read_face_labels(
            label_path, faces, len(vertices), label_names, polygon_of_face, label_overlap
        )
        metadata.update(label_file=str(label_path), label_overlaps=overlaps)
    return RawShape(source=src, vertices=vertices, faces=faces, face_labels=face_labels, metadata=metadata)
