"""Isotropic remeshing of a closed mesh to well-shaped faces (pymeshlab), for a template about to be deformed.

A deformation that squeezes a region presses faces that are long compared with the gap into each other
(bench/results/template_mesh.md): a template of even, well-shaped faces of a few percent of its diagonal
follows the map where a simplified mesh's slivers cannot. `remesh_isotropic` is pymeshlab's explicit
isotropic remeshing; its result is checked (closed and manifold where the input is, volume kept) and
otherwise refused with the reason, so that the caller keeps the input mesh and says why.
"""

from __future__ import annotations

import importlib.metadata
from dataclasses import dataclass, field

import numpy as np

from pipeline.geometry.measures import as_mesh_arrays, is_watertight_manifold, mesh_volume, transfer_face_labels

REMESH_LIBRARY = "pymeshlab"


def remesh_library() -> str:
    """The library that remeshes and its version ("pymeshlab 2025.7.post1"): part of a remeshed mesh's key."""
    return f"{REMESH_LIBRARY} {importlib.metadata.version(REMESH_LIBRARY)}"


@dataclass
class RemeshResult:
    """A remeshed mesh, or the input mesh with `reason` saying why the remesh was refused."""

    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int64
    face_labels: np.ndarray  # (F,) int32
    remeshed: bool
    reason: str = ""  # why the input was kept ("" when remeshed)
    stats: dict = field(default_factory=dict)


def _pymeshlab_remesh(v: np.ndarray, f: np.ndarray, edge: float, iterations: int) -> tuple[np.ndarray, np.ndarray]:
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(v, f.astype(np.int32)))
    ms.meshing_isotropic_explicit_remeshing(targetlen=pymeshlab.PercentageValue(100.0 * edge), iterations=iterations)
    ms.meshing_remove_unreferenced_vertices()
    mesh = ms.current_mesh()
    return np.asarray(mesh.vertex_matrix(), np.float64), np.asarray(mesh.face_matrix(), np.int64)


def remesh_isotropic(
    vertices: np.ndarray,
    faces: np.ndarray,
    face_labels: np.ndarray | None = None,
    edge: float = 0.02,
    iterations: int = 6,
    max_volume_change: float = 0.05,
    source: str = "mesh",
) -> RemeshResult:
    """Remesh (V, 3) / (F, 3) to edges of about `edge` x its bounding-box diagonal (pymeshlab's isotropic
    explicit remeshing, `iterations` rounds of split, collapse, flip and smooth). Labels (F,) go to the new
    faces from the nearest input faces. Refused, the input kept with the reason, when pymeshlab raises, when
    the result of a closed input is not closed and manifold, or when the enclosed volume changes by more
    than `max_volume_change` (relative)."""
    v, f, labels = as_mesh_arrays(vertices, faces, face_labels, source)
    if not 0 < edge < 1 or iterations < 1:
        raise ValueError(f"{source}: remesh edge must be in (0, 1) of the diagonal and iterations >= 1")
    closed = is_watertight_manifold(f)
    stats = {"input_faces": len(f), "edge": edge, "iterations": iterations}

    def kept(reason: str) -> RemeshResult:
        return RemeshResult(v, f, labels, False, f"remesh refused: {reason}", stats | {"faces": len(f)})

    try:
        nv, nf = _pymeshlab_remesh(v, f, edge, iterations)
    except Exception as exc:  # pymeshlab's own errors (PyMeshLabException and others)
        return kept(f"{REMESH_LIBRARY} failed ({type(exc).__name__}: {exc})")
    if len(nf) == 0 or not np.isfinite(nv).all():
        return kept("empty or non-finite result")
    if closed and not is_watertight_manifold(nf):
        return kept("the result of a closed mesh is open or non-manifold")
    if closed:
        vol0, vol1 = mesh_volume(v, f), mesh_volume(nv, nf)
        change = abs(vol1 - vol0) / abs(vol0) if vol0 else 0.0
        stats["volume_change"] = round(float(change), 6)
        if change > max_volume_change:
            return kept(f"volume changed by {change:.1%} (more than {max_volume_change:.0%})")
    stats["faces"] = len(nf)
    return RemeshResult(nv, nf, transfer_face_labels(v, f, labels, nv, nf), True, "", stats)
