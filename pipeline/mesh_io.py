"""Reading meshes and their part labels from files, with a clear error for every bad file.

``load_mesh_file`` returns a ``RawShape`` (vertices, triangles, optional per-face labels) or raises
``InvalidMeshError(path, reason)``. OBJ files are read by a small parser of our own, which keeps
the file's vertex and face order (per-vertex and per-face label files refer to it) and knows
which polygon every triangle came from; the other formats go through trimesh with processing off.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.errors import InvalidMeshError

__all__ = [
    "RawShape",
    "MESH_SUFFIXES",
    "LABEL_SUFFIXES",
    "DEFAULT_MAX_FACES",
    "load_mesh_file",
    "find_label_file",
    "read_face_labels",
]

MESH_SUFFIXES = (".obj", ".off", ".ply", ".stl", ".glb", ".gltf")
LABEL_SUFFIXES = (".seg", ".json")
DEFAULT_MAX_FACES = 5_000_000
# Files larger than this are refused before reading (a 5M-face OBJ is ~250 MB).
DEFAULT_MAX_BYTES = 2_000_000_000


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
# OBJ
# --------------------------------------------------------------------------------------------


def _read_obj(path: Path, text: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices, fan-triangulated faces and the polygon index of every triangle."""
    verts: list[list[float]] = []
    tris: list[tuple[int, int, int]] = []
    poly_of_tri: list[int] = []
    n_poly = 0
    for lineno, line in enumerate(text.splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        tag = parts[0]
        if tag == "v":
            if len(parts) < 4:
                raise InvalidMeshError(str(path), f"line {lineno}: vertex with fewer than 3 coordinates")
            try:
                verts.append([float(parts[1]), float(parts[2]), float(parts[3])])
            except ValueError:
                raise InvalidMeshError(
                    str(path), f"line {lineno}: vertex coordinates are not numbers"
                ) from None
        elif tag == "f":
            try:
                idx = [int(tok.split("/", 1)[0]) for tok in parts[1:]]
            except ValueError:
                raise InvalidMeshError(str(path), f"line {lineno}: face indices are not integers") from None
            nv = len(verts)
            resolved = []
            for i in idx:
                # OBJ indices are 1-based; negative ones count back from the last vertex read.
                j = i - 1 if i > 0 else nv + i
                if i == 0 or j < 0:
                    raise InvalidMeshError(str(path), f"line {lineno}: face index {i} out of range")
                resolved.append(j)
            if len(resolved) < 3:
                continue
            for k in range(1, len(resolved) - 1):
                tris.append((resolved[0], resolved[k], resolved[k + 1]))
                poly_of_tri.append(n_poly)
            n_poly += 1
    v = np.asarray(verts, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(tris, dtype=np.int64).reshape(-1, 3)
    return v, f, np.asarray(poly_of_tri, dtype=np.int64)


# --------------------------------------------------------------------------------------------
# Other formats through trimesh
# --------------------------------------------------------------------------------------------


def _read_with_trimesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    src = str(path)
    try:
        loaded = trimesh.load(src, file_type=path.suffix.lower().lstrip("."), process=False)
    except Exception as exc:  # trimesh raises anything from ValueError to struct.error on bad bytes
        raise InvalidMeshError(
            src, f"cannot be read as {path.suffix.lower()}: {type(exc).__name__}: {exc}"
        ) from exc
    if isinstance(loaded, trimesh.Trimesh):
        return np.asarray(loaded.vertices, dtype=np.float64), np.asarray(loaded.faces, dtype=np.int64)
    if isinstance(loaded, trimesh.Scene):
        vs, fs, offset, other = [], [], 0, []
        # Walk the scene graph so that instanced geometry appears once per instance, in place.
        for node in loaded.graph.nodes_geometry:
            transform, geom_name = loaded.graph[node]
            geom = loaded.geometry.get(geom_name)
            if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
                other.append(type(geom).__name__)
                continue
            v = np.asarray(geom.vertices, dtype=np.float64)
            v = v @ transform[:3, :3].T + transform[:3, 3]
            vs.append(v)
            fs.append(np.asarray(geom.faces, dtype=np.int64) + offset)
            offset += len(v)
        if not vs:
            what = f" (only {', '.join(sorted(set(other)))})" if other else ""
            raise InvalidMeshError(src, f"contains no triangle mesh{what}")
        return np.concatenate(vs), np.concatenate(fs)
    if isinstance(loaded, trimesh.PointCloud):
        raise InvalidMeshError(src, f"is a point cloud ({len(loaded.vertices)} points, no faces), not a mesh")
    raise InvalidMeshError(src, f"is not a triangle mesh (read as {type(loaded).__name__})")


# --------------------------------------------------------------------------------------------
# Labels
# --------------------------------------------------------------------------------------------


def read_face_labels(
    label_path: Path,
    faces: np.ndarray,
    n_vertices: int,
    label_names: list[str] | None = None,
    polygon_of_face: np.ndarray | None = None,
) -> np.ndarray:
    """Per-face label ids (F,) int32 from a ``.seg`` or ``.json`` label file.

    ``.seg``: one integer per line, one line per face (per triangle, or per polygon of the file
    when ``polygon_of_face`` maps triangles to polygons); -1 = unlabelled; ids must be below
    ``len(label_names)`` when names are given. ``.json``: ``{label_name: [vertex ids]}``; a face takes
    the most frequent label of its labelled vertices (ties: the lower id; none: -1); names map to
    ids by their position in ``label_names``. Every problem raises InvalidMeshError naming the label file.
    """
    label_path = Path(label_path)
    src = str(label_path)
    n_faces = len(faces)
    try:
        text = label_path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise InvalidMeshError(src, f"cannot read label file: {exc}") from exc
    suffix = label_path.suffix.lower()
    if suffix == ".seg":
        lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
        try:
            values = np.asarray([int(ln) for ln in lines], dtype=np.int64)
        except ValueError:
            raise InvalidMeshError(src, "label file has a line that is not an integer") from None
        n_poly = (
            int(polygon_of_face.max()) + 1 if polygon_of_face is not None and len(polygon_of_face) else None
        )
        if len(values) == n_faces:
            labels = values
        elif n_poly is not None and len(values) == n_poly:
            labels = values[polygon_of_face]
        else:
            expect = f"{n_faces} triangles" + (
                f" or {n_poly} polygons" if n_poly not in (None, n_faces) else ""
            )
            raise InvalidMeshError(src, f"label file has {len(values)} lines but the mesh has {expect}")
        if len(labels) and labels.min() < -1:
            raise InvalidMeshError(
                src, f"label id {int(labels.min())} is negative (only -1 = unlabelled allowed)"
            )
        if label_names is not None and len(labels) and labels.max() >= len(label_names):
            raise InvalidMeshError(
                src,
                f"label id {int(labels.max())} has no name ({len(label_names)} label names: {label_names})",
            )
        return labels.astype(np.int32)
    if suffix == ".json":
        if label_names is None:
            raise InvalidMeshError(
                src, "a JSON label file needs the catalog's label names to map names to ids"
            )
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InvalidMeshError(src, f"label file is not valid JSON: {exc}") from exc
        if not isinstance(data, dict):
            raise InvalidMeshError(src, "label file must be a JSON object {label_name: [vertex ids]}")
        vertex_labels = np.full(n_vertices, -1, dtype=np.int64)
        for name, ids in data.items():
            if name not in label_names:
                raise InvalidMeshError(src, f"unknown label {name!r}; label names: {label_names}")
            if not isinstance(ids, list) or not all(
                isinstance(i, int) and not isinstance(i, bool) for i in ids
            ):
                raise InvalidMeshError(src, f"label {name!r} must map to a list of integer vertex ids")
            arr = np.asarray(ids, dtype=np.int64)
            if len(arr) and (arr.min() < 0 or arr.max() >= n_vertices):
                bad = int(arr.min()) if arr.min() < 0 else int(arr.max())
                raise InvalidMeshError(
                    src, f"label {name!r}: vertex id {bad} out of range for {n_vertices} vertices"
                )
            lid = label_names.index(name)
            clash = arr[(vertex_labels[arr] != -1) & (vertex_labels[arr] != lid)]
            if len(clash):
                raise InvalidMeshError(src, f"vertex {int(clash[0])} has two labels")
            vertex_labels[arr] = lid
        return _majority_face_labels(vertex_labels[faces], len(label_names))
    raise InvalidMeshError(src, f"unknown label file type {suffix!r}; expected one of {LABEL_SUFFIXES}")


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
) -> RawShape:
    """Read a triangle mesh (and optionally its part labels) from a file.

    Scenes (several geometries, e.g. GLB) are concatenated with their node transforms applied;
    polygons are fan-triangulated. Raises InvalidMeshError(path, reason) when the file is missing,
    empty, too large, of unknown format, unreadable or corrupt, holds no triangles (a point cloud,
    a text file), has non-finite coordinates or a face index out of range, or has more than
    ``max_faces`` triangles; label file problems raise InvalidMeshError naming the label file.
    """
    path = Path(path)
    src = str(path)
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise InvalidMeshError(src, f"unknown mesh format {suffix!r}; supported: {', '.join(MESH_SUFFIXES)}")
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise InvalidMeshError(src, f"cannot be read: {exc}") from exc
    if size == 0:
        raise InvalidMeshError(src, "file is empty")
    if size > max_bytes:
        raise InvalidMeshError(src, f"file is too large ({size} bytes > limit {max_bytes})")

    polygon_of_face = None
    if suffix == ".obj":
        try:
            text = path.read_bytes().decode("utf-8", errors="replace")
        except OSError as exc:
            raise InvalidMeshError(src, f"cannot be read: {exc}") from exc
        vertices, faces, polygon_of_face = _read_obj(path, text)
        if len(faces) == 0:
            what = f"{len(vertices)} vertices and no faces" if len(vertices) else "no vertices and no faces"
            raise InvalidMeshError(src, f"contains no triangles ({what}): not an OBJ mesh")
    else:
        vertices, faces = _read_with_trimesh(path)

    if len(faces) == 0:
        raise InvalidMeshError(src, "contains no triangles")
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

    face_labels = None
    if label_path is not None:
        face_labels = read_face_labels(label_path, faces, len(vertices), label_names, polygon_of_face)
    metadata = {"format": suffix.lstrip("."), "file_bytes": int(size)}
    if label_path is not None:
        metadata["label_file"] = str(label_path)
    return RawShape(source=src, vertices=vertices, faces=faces, face_labels=face_labels, metadata=metadata)
