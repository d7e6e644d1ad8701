"""Sampling a mesh: area-uniform surface points (with normals and labels) and occupancy points."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.errors import InvalidMeshError
from pipeline.geometry.measures import face_areas, face_normals, inside_mesh


@dataclass
class SurfaceSamples:
    points: np.ndarray  # (N, 3) float64, on the surface
    normals: np.ndarray  # (N, 3) float64, unit normal of the face each point lies on (as it is wound)
    labels: np.ndarray  # (N,) int32, label of that face (-1 when the mesh has none)
    face_index: np.ndarray  # (N,) int64


def sample_surface(
    vertices: np.ndarray,
    faces: np.ndarray,
    n: int,
    rng: np.random.Generator | int = 0,
    face_labels: np.ndarray | None = None,
    source: str = "mesh",
) -> SurfaceSamples:
    """``n`` points uniform by area on a triangle mesh, with their face normals and labels.

    Deterministic for a seed (``rng`` may be a Generator or an int seed). Raises InvalidMeshError naming
    ``source`` when the mesh has no faces, no area or non-finite vertices; ValueError for malformed arrays.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"expected vertices (V, 3) and faces (F, 3), got {v.shape} and {f.shape}")
    if len(f) == 0:
        raise InvalidMeshError(source, "mesh has no faces to sample")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"face indices out of range for {len(v)} vertices")
    if not np.isfinite(v[f]).all():
        raise InvalidMeshError(source, "mesh has non-finite vertex coordinates")
    rng = np.random.default_rng(rng) if not isinstance(rng, np.random.Generator) else rng
    areas = face_areas(v, f)
    total = areas.sum()
    if not total > 0:
        raise InvalidMeshError(source, "mesh has zero surface area")
    # side="right" never picks a zero-area face: its cdf value equals its predecessor's.
    cdf = np.cumsum(areas) / total
    idx = np.minimum(np.searchsorted(cdf, rng.random(n), side="right"), len(f) - 1)
    # Uniform barycentric coordinates by reflecting the unit square onto the triangle.
    u, w = rng.random(n), rng.random(n)
    flip = u + w > 1
    u[flip], w[flip] = 1 - u[flip], 1 - w[flip]
    tri = v[f[idx]]
    points = tri[:, 0] + u[:, None] * (tri[:, 1] - tri[:, 0]) + w[:, None] * (tri[:, 2] - tri[:, 0])
    normals = face_normals(v, f)[idx]
    if face_labels is None:
        labels = np.full(n, -1, dtype=np.int32)
    else:
        labels = np.asarray(face_labels, dtype=np.int32)[idx]
    return SurfaceSamples(points, normals, labels, idx.astype(np.int64))


@dataclass
class OccupancySamples:
    points: np.ndarray  # (N, 3) float64: first n_uniform uniform in the padded cube, then near-surface
    occupancy: np.ndarray  # (N,) bool, True inside
    n_uniform: int


def sample_occupancy(
    vertices: np.ndarray,
    faces: np.ndarray,
    n: int,
    rng: np.random.Generator,
    near_surface_fraction: float = 0.5,
    near_surface_sigma: float = 0.01,
    padding: float = 0.1,
) -> OccupancySamples:
    """Occupancy samples of a closed mesh in normalised coordinates.

    ``n - round(n * near_surface_fraction)`` points uniform in the cube
    [-0.5 - padding/2, 0.5 + padding/2]^3 come first (use them alone for IoU), then surface points
    displaced by isotropic Gaussian noise of std ``near_surface_sigma``. Inside = winding number > 0.5.
    """
    n_near = int(round(n * near_surface_fraction))
    n_uniform = n - n_near
    half = 0.5 + padding / 2.0
    uniform = rng.uniform(-half, half, size=(n_uniform, 3))
    near = sample_surface(vertices, faces, n_near, rng).points + rng.normal(0.0, near_surface_sigma, (n_near, 3))
    points = np.concatenate([uniform, near])
    return OccupancySamples(points, inside_mesh(vertices, faces, points), n_uniform)
