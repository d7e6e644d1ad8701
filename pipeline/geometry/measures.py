"""Measures of triangle meshes: areas, normals, volume, topology, the inside test, closest faces.

Plain arrays in and out (vertices (V, 3) float64, faces (F, 3) int64, per-face labels (F,) int32 with
-1 = unlabelled). The inside test is the generalised winding number (libigl; robust on meshes that are
only nearly closed): inside = winding number > 0.5. The unit cube is Occupancy Networks' (bounding box
centred at the origin, longest side 1).
"""

from __future__ import annotations

from dataclasses import dataclass

import igl
import numpy as np
from scipy import sparse
from scipy.sparse import csgraph

from pipeline.errors import InvalidMeshError
from shapeflow_model import enclosed_volume

# --------------------------------------------------------------------------------------------
# Basic measures
# --------------------------------------------------------------------------------------------


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area of each triangle, (F,), in squared input units."""
    tri = vertices[faces]
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit normal of each triangle (right-hand rule on the vertex order), (F, 3).

    Zero-area triangles get a zero vector rather than NaN.
    """
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)


def mesh_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Signed enclosed volume (``enclosed_volume``) about the vertex mean, so that it keeps its precision
    far from the origin; positive for a closed, outward-facing mesh."""
    v = np.asarray(vertices, dtype=np.float64)
    return float(enclosed_volume(v - v.mean(axis=0), faces))


# --------------------------------------------------------------------------------------------
# Topology
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MeshTopology:
    """Combinatorial facts about a triangle mesh."""

    n_vertices: int  # referenced vertices
    n_edges: int  # distinct undirected edges
    n_faces: int
    watertight: bool  # every undirected edge has exactly two faces
    winding_consistent: bool  # watertight and the two faces of every edge traverse it oppositely
    manifold_vertices: bool  # watertight and every vertex has a single fan of faces (no bow ties)
    n_components: int  # connected through shared edges
    euler: int  # V - E + F
    genus: int | None  # total genus sum over components, for closed manifold meshes only

    @property
    def closed_manifold(self) -> bool:
        """Watertight, consistently wound, manifold at every vertex."""
        return self.watertight and self.winding_consistent and self.manifold_vertices


def mesh_topology(faces: np.ndarray) -> MeshTopology:
    """Topology of a triangle mesh given its faces (F, 3); unreferenced vertices are ignored."""
    faces = np.asarray(faces, dtype=np.int64)
    n_faces = len(faces)
    if n_faces == 0:
        return MeshTopology(0, 0, 0, False, False, False, 0, 0, None)
    used = np.unique(faces)
    # Half-edge h = 3 f + k goes from faces[f, k] to faces[f, (k + 1) % 3].
    start = faces.reshape(-1)
    end = faces[:, [1, 2, 0]].reshape(-1)
    lo, hi = np.minimum(start, end), np.maximum(start, end)
    key = lo * (int(used.max()) + 1) + hi
    order = np.argsort(key, kind="stable")
    skey = key[order]
    uniq, first, counts = np.unique(skey, return_index=True, return_counts=True)
    n_edges = len(uniq)
    watertight = bool(np.all(counts == 2))
    euler = len(used) - n_edges + n_faces

    winding_consistent = False
    manifold_vertices = False
    if watertight:
        h1, h2 = order[first], order[first + 1]
        # Opposite traversal of a shared edge = consistent orientation.
        winding_consistent = bool(np.all(start[h1] == end[h2]))
        face_graph = sparse.coo_matrix((np.ones(len(h1)), (h1 // 3, h2 // 3)), shape=(n_faces, n_faces))
        n_components = csgraph.connected_components(face_graph, directed=False)[0]
        # Corners c = 3 f + k (face f at vertex faces[f, k]). Across each edge, join the corners of
        # the two faces that sit at the same vertex: a vertex is manifold iff its corners form one
        # connected fan.
        s1, e1 = h1, (h1 // 3) * 3 + (h1 % 3 + 1) % 3
        s2, e2 = h2, (h2 // 3) * 3 + (h2 % 3 + 1) % 3
        same = start[s1] == start[s2]
        a = np.concatenate([s1, e1])
        b = np.concatenate([np.where(same, s2, e2), np.where(same, e2, s2)])
        corner_graph = sparse.coo_matrix((np.ones(len(a)), (a, b)), shape=(3 * n_faces, 3 * n_faces))
        _, comp = csgraph.connected_components(corner_graph, directed=False)
        fans = np.unique(np.stack([start, comp], axis=1), axis=0)
        manifold_vertices = len(fans) == len(used)
    else:
        # Components through shared edges, counting every pair of faces on an edge.
        sfaces = order // 3
        same_edge = skey[1:] == skey[:-1]
        rows, cols = sfaces[1:][same_edge], sfaces[:-1][same_edge]
        face_graph = sparse.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_faces, n_faces))
        n_components = csgraph.connected_components(face_graph, directed=False)[0]

    genus = None
    if watertight and manifold_vertices:
        genus = int((2 * n_components - euler) // 2)
    return MeshTopology(
        n_vertices=len(used),
        n_edges=n_edges,
        n_faces=n_faces,
        watertight=watertight,
        winding_consistent=winding_consistent,
        manifold_vertices=manifold_vertices,
        n_components=int(n_components),
        euler=int(euler),
        genus=genus,
    )


def is_watertight_manifold(faces: np.ndarray) -> bool:
    """True for a closed, consistently wound, vertex-manifold triangle mesh."""
    return mesh_topology(faces).closed_manifold


def face_components(faces: np.ndarray) -> np.ndarray:
    """Component id per face, faces joined through shared vertices, (F,)."""
    n_faces = len(faces)
    n_vertices = int(faces.max()) + 1
    rows = np.repeat(np.arange(n_faces), 3)
    incidence = sparse.coo_matrix(
        (np.ones(3 * n_faces), (rows, faces.reshape(-1))), shape=(n_faces, n_vertices)
    ).tocsr()
    return csgraph.connected_components(incidence @ incidence.T, directed=False)[1]


def as_mesh_arrays(vertices, faces, face_labels, source):
    """(vertices float64, faces int64, labels int32 (-1 when None)) checked for shape; InvalidMeshError."""
    v = np.asarray(vertices)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise InvalidMeshError(source, f"no usable vertices (vertex array of shape {v.shape})")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise InvalidMeshError(source, f"no triangles (face array of shape {f.shape})")
    if not np.issubdtype(f.dtype, np.integer):
        raise InvalidMeshError(source, f"face indices are not integers (dtype {f.dtype})")
    v = v.astype(np.float64, copy=False)
    f = f.astype(np.int64, copy=False)
    if face_labels is None:
        labels = np.full(len(f), -1, dtype=np.int32)
    else:
        labels = np.asarray(face_labels)
        if labels.shape != (len(f),):
            raise InvalidMeshError(source, f"{labels.shape} face labels for {len(f)} faces")
        labels = labels.astype(np.int32, copy=False)
    return v, f, labels


# --------------------------------------------------------------------------------------------
# Inside test, closest faces, label transfer
# --------------------------------------------------------------------------------------------


# Below this many faces the exact winding number (a sum over all faces, in C++) beats the
# hierarchical approximation on 100k points (measured: 0.18 s vs 0.38 s at 500 faces).
EXACT_WINDING_MAX_FACES = 1000


def winding_number(
    vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, exact: bool | None = None
) -> np.ndarray:
    """Generalised winding number of the mesh at each point, (P,) float64.

    ~1 inside a closed outward-facing mesh, ~0 outside, ~0.5 across holes. ``exact=None``: exact
    for small meshes, libigl's fast (Barnes-Hut) approximation above ``EXACT_WINDING_MAX_FACES``
    faces (error well below 0.5 away from the surface). Points exactly ON the surface get an
    arbitrary value from the exact sum; the approximation gives them a smooth ~0.5.
    """
    points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0:
        return np.zeros(0)
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    if exact or (exact is None and len(f) <= EXACT_WINDING_MAX_FACES):
        return np.asarray(igl.winding_number(v, f, points), dtype=np.float64)
    return igl.fast_winding_number(v, f, points)


def inside_mesh(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Inside test (winding number > 0.5) for each point, (P,) bool."""
    return winding_number(vertices, faces, points) > 0.5


def closest_faces(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact distance from each point to the mesh and the index of the closest face.

    Returns (distances (P,) float64, face indices (P,) int64).
    """
    points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0:
        return np.zeros(0), np.zeros(0, dtype=np.int64)
    sq, idx, _ = igl.point_mesh_squared_distance(
        points, np.ascontiguousarray(vertices, dtype=np.float64), np.ascontiguousarray(faces, dtype=np.int64)
    )
    return np.sqrt(np.maximum(sq, 0.0)), np.asarray(idx, dtype=np.int64)


# Barycentric points inside a face that vote for its label: the centroid (counted twice, so it
# breaks ties) and one point towards each corner.
_VOTE_BARY = np.array([[1 / 3, 1 / 3, 1 / 3], [2 / 3, 1 / 6, 1 / 6], [1 / 6, 2 / 3, 1 / 6], [1 / 6, 1 / 6, 2 / 3]])
_VOTE_WEIGHT = np.array([2.0, 1.0, 1.0, 1.0])


def transfer_face_labels(
    src_vertices: np.ndarray,
    src_faces: np.ndarray,
    src_labels: np.ndarray,
    dst_vertices: np.ndarray,
    dst_faces: np.ndarray,
) -> np.ndarray:
    """Label each face of a new mesh by the labels of the nearest faces of an old one.

    Four points of each new face (centroid and three towards its corners) look up the exact
    closest old face; the label with most votes wins (the centroid breaks ties). Works for any
    pair of meshes describing the same surface: repaired, remeshed or simplified. Returns (F_dst,) int32.
    """
    src_labels = np.asarray(src_labels, dtype=np.int32)
    if len(dst_faces) == 0:
        return np.zeros(0, dtype=np.int32)
    uniq = np.unique(src_labels)
    if len(uniq) == 1:
        return np.full(len(dst_faces), uniq[0], dtype=np.int32)
    tri = np.asarray(dst_vertices, dtype=np.float64)[dst_faces]
    pts = np.einsum("kj,fjd->fkd", _VOTE_BARY, tri).reshape(-1, 3)
    _, idx = closest_faces(src_vertices, src_faces, pts)
    votes_label = np.searchsorted(uniq, src_labels[idx]).reshape(len(dst_faces), len(_VOTE_BARY))
    tally = np.zeros((len(dst_faces), len(uniq)))
    np.add.at(tally, (np.arange(len(dst_faces))[:, None], votes_label), _VOTE_WEIGHT[None, :])
    return uniq[np.argmax(tally, axis=1)].astype(np.int32)


# --------------------------------------------------------------------------------------------
# Normalisation
# --------------------------------------------------------------------------------------------


def normalise_to_unit_cube(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Centre the bounding box at the origin and scale its longest side to 1 (OccNet convention).

    Returns (normalised vertices (V, 3) float64, center (3,) float64, scale) with
    ``normalised = (vertices - center) * scale``; invert with ``vertices = normalised / scale + center``.
    """
    v = np.asarray(vertices, dtype=np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    extent = float((hi - lo).max())
    if not extent > 0:
        raise ValueError("cannot normalise a mesh of zero extent")
    center = (lo + hi) / 2.0
    scale = 1.0 / extent
    return (v - center) * scale, center, scale
