"""The one place that reads geometry files: a registry of readers by file suffix.

`read_geometry(path)` returns a `Geometry` (vertices, triangles, optional colours) for any registered
suffix, or raises `InvalidMeshError(path, reason)`: missing, empty, too large, unknown format, corrupt.
`read_mesh` asks for triangles (a point cloud is refused, saying so), `read_points` for points (any
format: a mesh gives its vertices). OBJ goes through a small parser of our own that keeps the file's
vertex and face order (label files refer to it), knows which polygon every triangle came from and refuses
a polygon of more than `MAX_POLYGON_VERTICES` (its fan would be that many slivers); the
other mesh formats go through trimesh with processing off (vertex order kept), scenes concatenated with
their node transforms; XYZ (text, first three columns) and NPY ((N, >=3) arrays) are point clouds.
Before a mesh is parsed, its size is counted cheaply (`count_elements`: OBJ lines counted in blocks, the
PLY/OFF header, the STL triangle count), so that a mesh over the face limit is refused in a second, not
after a parse that needs tens of GB.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import InvalidMeshError, ShapeFlowError

MESH_SUFFIXES = (".obj", ".off", ".ply", ".stl", ".glb", ".gltf")
POINT_SUFFIXES = (".ply", ".xyz", ".npy")
# Files larger than this are refused before reading (a 5M-face OBJ is ~250 MB).
DEFAULT_MAX_BYTES = 2_000_000_000
# A polygon of more vertices is refused: its fan is as many slivers around one vertex, and repairing those
# costs faster than quadratically (measured on a flat disc, pymeshlab's repair and a 20,000-point winding
# number: 3 s at 3,000 vertices, 33 s at 10,000; 100,000 ran past the 600-s item bound; a flat disc at this
# limit fails its whole preprocess in 21 s). Real n-gons (caps, outlines) stay far below it.
MAX_POLYGON_VERTICES = 4096


@dataclass
class Geometry:
    """What a geometry file holds, in the file's own vertex order."""

    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int64; no rows for a point cloud
    colors: np.ndarray | None = None  # (V, 3|4) uint8 when asked for and present
    polygon_of_face: np.ndarray | None = None  # (F,) polygon index of each triangle (OBJ)
    kind: str = "mesh"  # "mesh", "point cloud", or what else the file turned out to hold


def _read_obj(path: Path, colors: bool) -> Geometry:
    """Vertices, fan-triangulated faces and the polygon index of every triangle (the file streamed by line)."""
    with open(path, "rb") as handle:
        return _parse_obj_lines(str(path), _lines(handle))


def _lines(handle):
    """The file's lines, "\r" (old Mac) line ends included."""
    for line in handle:
        if b"\r" in line:
            yield from line.splitlines()
        else:
            yield line


def _parse_obj_lines(src: str, lines) -> Geometry:
    verts: list[list[float]] = []
    tris: list[tuple[int, int, int]] = []
    poly_of_tri: list[int] = []
    n_poly = 0
    for lineno, line in enumerate(lines, start=1):
        parts = line.split()
        if not parts:
            continue
        if parts[0] == b"v":
            if len(parts) < 4:
                raise InvalidMeshError(src, f"line {lineno}: vertex with fewer than 3 coordinates")
            try:
                verts.append([float(parts[1]), float(parts[2]), float(parts[3])])
            except ValueError:
                raise InvalidMeshError(src, f"line {lineno}: vertex coordinates are not numbers") from None
        elif parts[0] == b"f":
            try:
                idx = [int(tok.split(b"/", 1)[0]) for tok in parts[1:]]
            except ValueError:
                raise InvalidMeshError(src, f"line {lineno}: face indices are not integers") from None
            if len(idx) > MAX_POLYGON_VERTICES:
                raise InvalidMeshError(
                    src,
                    f"line {lineno}: a polygon of {len(idx)} vertices (more than "
                    f"{MAX_POLYGON_VERTICES}); triangulate the mesh first (in a mesh editor)",
                )
            resolved = []
            for i in idx:
                # OBJ indices are 1-based; negative ones count back from the last vertex read.
                j = i - 1 if i > 0 else len(verts) + i
                if i == 0 or j < 0:
                    raise InvalidMeshError(src, f"line {lineno}: face index {i} out of range")
                resolved.append(j)
            for k in range(1, len(resolved) - 1):
                tris.append((resolved[0], resolved[k], resolved[k + 1]))
                poly_of_tri.append(n_poly)
            n_poly += len(resolved) >= 3
    v = np.asarray(verts, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(tris, dtype=np.int64).reshape(-1, 3)
    kind = "mesh" if len(f) else ("point cloud" if len(v) else "nothing")
    return Geometry(v, f, None, np.asarray(poly_of_tri, dtype=np.int64), kind)


def _visual_colors(geom) -> np.ndarray | None:
    kind = getattr(getattr(geom, "visual", None), "kind", None)
    if kind in ("vertex", "face"):
        return np.asarray(geom.visual.vertex_colors, dtype=np.uint8)
    if kind == "texture":
        return np.asarray(geom.visual.to_color().vertex_colors, dtype=np.uint8)
    return None


def _read_trimesh(path: Path, colors: bool) -> Geometry:
    import trimesh

    try:
        loaded = trimesh.load(str(path), file_type=path.suffix.lower().lstrip("."), process=False)
    except Exception as exc:  # trimesh raises anything from ValueError to struct.error on bad bytes
        reason = f"cannot be read as {path.suffix.lower()}: {type(exc).__name__}: {exc}"
        raise InvalidMeshError(str(path), reason) from exc
    if isinstance(loaded, trimesh.Scene):
        meshes, clouds, other = [], [], []
        # Walk the scene graph so that instanced geometry appears once per instance, in place.
        for node in loaded.graph.nodes_geometry:
            transform, geom_name = loaded.graph[node]
            geom = loaded.geometry.get(geom_name)
            if isinstance(geom, trimesh.Trimesh) and len(geom.faces):
                meshes.append((geom, transform))
            elif isinstance(geom, trimesh.PointCloud):
                clouds.append((geom, transform))
            else:
                other.append(type(geom).__name__)
        parts = meshes or clouds
        if not parts:
            what = f" (only {', '.join(sorted(set(other)))})" if other else ""
            return Geometry(np.zeros((0, 3)), np.zeros((0, 3), np.int64), kind=f"no triangle mesh{what}")
        vs, fs, cs, offset = [], [], [], 0
        for geom, transform in parts:
            v = np.asarray(geom.vertices, dtype=np.float64) @ transform[:3, :3].T + transform[:3, 3]
            vs.append(v)
            fs.append(np.asarray(getattr(geom, "faces", np.zeros((0, 3))), dtype=np.int64).reshape(-1, 3) + offset)
            offset += len(v)
            c = _point_colors(geom) if colors else None
            cs.append(c if c is not None and len(c) == len(v) else None)
        joined = np.concatenate(cs) if colors and all(c is not None for c in cs) else None
        return Geometry(np.concatenate(vs), np.concatenate(fs), joined, kind="mesh" if meshes else "point cloud")
    if isinstance(loaded, trimesh.Trimesh):
        c = _point_colors(loaded) if colors else None
        return Geometry(np.asarray(loaded.vertices, np.float64), np.asarray(loaded.faces, np.int64), c)
    if isinstance(loaded, trimesh.PointCloud):
        c = _point_colors(loaded) if colors else None
        return Geometry(np.asarray(loaded.vertices, np.float64), np.zeros((0, 3), np.int64), c, kind="point cloud")
    return Geometry(np.zeros((0, 3)), np.zeros((0, 3), np.int64), kind=type(loaded).__name__)


def _point_colors(geom) -> np.ndarray | None:
    import trimesh

    if isinstance(geom, trimesh.PointCloud):
        c = np.asarray(getattr(geom, "colors", []))
        return c.astype(np.uint8) if len(c) == len(geom.vertices) else None
    return _visual_colors(geom)


def _points_array(pts: np.ndarray, src: str) -> Geometry:
    pts = np.asarray(pts)
    if pts.ndim != 2 or pts.shape[1] < 3 or not np.issubdtype(pts.dtype, np.number):
        raise InvalidMeshError(src, f"expected an (N, 3) array of numbers, got shape {pts.shape} ({pts.dtype})")
    return Geometry(pts[:, :3].astype(np.float64), np.zeros((0, 3), np.int64), kind="point cloud")


def _read_xyz(path: Path, colors: bool) -> Geometry:
    return _points_array(np.loadtxt(path, comments="#", ndmin=2), str(path))


def _read_npy(path: Path, colors: bool) -> Geometry:
    return _points_array(np.load(path, allow_pickle=False), str(path))


# suffix -> reader(path, colors) -> Geometry
READERS: dict[str, Callable[[Path, bool], Geometry]] = {
    ".obj": _read_obj,
    **{suffix: _read_trimesh for suffix in (".off", ".ply", ".stl", ".glb", ".gltf")},
    ".xyz": _read_xyz,
    ".npy": _read_npy,
}


def _count_lines(path: Path, starts: tuple[bytes, ...]) -> list[int]:
    """How many lines of the file start with each of `starts` (each a keyword and a space), in 16 MB blocks."""
    counts = [0] * len(starts)
    previous = b"\n"
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 24), b""):
            data = previous[-2:] + block  # a keyword split across two blocks is counted once
            for k, start in enumerate(starts):
                counts[k] += data.count(b"\n" + start) + data.count(b"\n" + start.replace(b" ", b"\t"))
            previous = block
    return counts


def _header_words(path: Path, limit: int = 1 << 16) -> list[list[bytes]]:
    with open(path, "rb") as handle:
        head = handle.read(limit)
    return [line.split() for line in head.splitlines() if line.strip() and not line.lstrip().startswith(b"#")]


def _count_ply(path: Path) -> tuple[int, int] | None:
    counts = {}
    for words in _header_words(path):
        if words[0] == b"end_header":
            return counts.get(b"vertex", 0), counts.get(b"face", 0)
        if words[0] == b"element" and len(words) == 3 and words[2].isdigit():
            counts[words[1]] = int(words[2])
    return None


def _count_off(path: Path) -> tuple[int, int] | None:
    words = [w for line in _header_words(path, 4096)[:2] for w in line]
    if not words or not words[0].endswith(b"OFF"):
        return None
    numbers = [w for w in words[1:4] if w.isdigit()]
    return (int(numbers[0]), int(numbers[1])) if len(numbers) >= 2 else None


def _count_stl(path: Path) -> tuple[int, int] | None:
    size = path.stat().st_size
    with open(path, "rb") as handle:
        head = handle.read(84)
    if len(head) == 84 and 84 + 50 * int.from_bytes(head[80:84], "little") == size:
        n = int.from_bytes(head[80:84], "little")
        return 3 * n, n
    if head.lstrip().lower().startswith(b"solid"):
        (n,) = _count_lines(path, (b"facet ",))
        return 3 * n, n
    return None


def count_elements(path: Path) -> tuple[int, int] | None:
    """(vertices, faces) a mesh file declares or holds, counted without parsing it (polygons count as one
    face); None for formats it cannot count cheaply (GLB/GLTF) or a header it does not understand."""
    suffix = path.suffix.lower()
    if suffix == ".obj":
        return tuple(_count_lines(path, (b"v ", b"f ")))
    counter = {".ply": _count_ply, ".off": _count_off, ".stl": _count_stl}.get(suffix)
    return counter(path) if counter else None


def _check_counts(path: Path, max_faces: int) -> None:
    counts = count_elements(path)
    if counts is None:
        return
    # Even a triangle soup of max_faces faces has no more than 3 x max_faces vertices.
    for n, what, limit in ((counts[1], "faces", max_faces), (counts[0], "vertices", 3 * max_faces)):
        if n > limit:
            raise InvalidMeshError(str(path), f"mesh is too large ({n} {what} counted before parsing > limit {limit})")


def read_geometry(
    path: str | Path,
    suffixes: tuple[str, ...] = tuple(READERS),
    what: str = "geometry",
    colors: bool = False,
    max_bytes: int = DEFAULT_MAX_BYTES,
    max_faces: int | None = None,
) -> Geometry:
    """Read any registered file (of `suffixes`); InvalidMeshError names the file and the reason.
    `max_faces`: a mesh counted over it (`count_elements`) is refused before it is parsed."""
    path = Path(path)
    src = str(path)
    suffix = path.suffix.lower()
    if suffix not in suffixes:
        raise InvalidMeshError(src, f"unknown {what} format {suffix!r}; supported: {', '.join(suffixes)}")
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise InvalidMeshError(src, "file not found") from None
    except OSError as exc:
        raise InvalidMeshError(src, f"cannot be read: {exc}") from exc
    if size == 0:
        raise InvalidMeshError(src, "file is empty")
    if size > max_bytes:
        raise InvalidMeshError(src, f"file is too large ({size} bytes > limit {max_bytes})")
    try:
        if max_faces is not None:
            _check_counts(path, max_faces)
        return READERS[suffix](path, colors)
    except ShapeFlowError:
        raise
    except Exception as exc:  # numpy and parsers raise many types for corrupt files: one error, file named
        raise InvalidMeshError(src, f"cannot be read: {type(exc).__name__}: {exc}") from exc


def read_mesh(
    path: str | Path, colors: bool = False, max_bytes: int = DEFAULT_MAX_BYTES, max_faces: int | None = None
) -> Geometry:
    """A triangle mesh (OBJ, OFF, PLY, STL, GLB/GLTF); a file without triangles is refused, saying what it holds."""
    geom = read_geometry(path, MESH_SUFFIXES, "mesh", colors, max_bytes, max_faces)
    if len(geom.faces) == 0:
        src, n = str(path), len(geom.vertices)
        if Path(path).suffix.lower() == ".obj":
            what = f"{n} vertices and no faces" if n else "no vertices and no faces"
            raise InvalidMeshError(src, f"contains no triangles ({what}): not an OBJ mesh")
        if geom.kind == "point cloud":
            raise InvalidMeshError(src, f"is a point cloud ({n} points, no faces), not a mesh")
        if geom.kind.startswith("no "):
            raise InvalidMeshError(src, f"contains {geom.kind}")
        if geom.kind == "mesh":
            raise InvalidMeshError(src, "contains no triangles")
        raise InvalidMeshError(src, f"is not a triangle mesh (read as {geom.kind})")
    return geom


def read_points(path: str | Path, min_points: int = 1) -> np.ndarray:
    """Points (N, 3) float32 of a PLY, XYZ or NPY file (a mesh gives its vertices); at least `min_points`
    finite, not all coincident."""
    src = str(path)
    pts = read_geometry(path, POINT_SUFFIXES, "point cloud").vertices
    if not np.isfinite(pts).all():
        raise InvalidMeshError(src, "points contain NaN or infinite values")
    if len(pts) < min_points:
        raise InvalidMeshError(src, f"only {len(pts)} points (at least {min_points} are needed)")
    if not float(np.ptp(pts, axis=0).max()) > 0:
        raise InvalidMeshError(src, "all points coincide")
    return pts.astype(np.float32)
