"""Simplification of a closed mesh by quadric decimation, keeping it closed, manifold and in one piece."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.geometry.measures import as_mesh_arrays, mesh_topology, mesh_volume, transfer_face_labels
from pipeline.geometry.repair import _finish, _pymeshlab_repair

# --------------------------------------------------------------------------------------------
# Simplification
# --------------------------------------------------------------------------------------------


@dataclass
class SimplifyResult:
    """A simplified closed mesh (or the input, when simplifying would break it)."""

    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int64
    face_labels: np.ndarray  # (F,) int32
    stats: dict = field(default_factory=dict)


def simplify_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    face_labels: np.ndarray | None,
    target_faces: int,
    source: str = "mesh",
    max_volume_change: float = 0.1,
) -> SimplifyResult:
    """Quadric decimation (fast-simplification) of a closed mesh to about ``target_faces`` faces.

    The result must stay closed, consistently wound and manifold (after a pymeshlab repair if
    needed), in no more pieces than the input, with a volume within ``max_volume_change``
    (relative) of the input; otherwise milder
    targets (2x, 4x, ...) are tried,
    and in the end the input is kept unsimplified (``stats["simplified"]`` is False and
    ``stats["reason"]`` says why). Labels go to the new faces from the nearest input faces.
    """
    import fast_simplification

    v, f, labels = as_mesh_arrays(vertices, faces, face_labels, source)
    stats: dict = {"input_faces": len(f), "target_faces": int(target_faces), "attempts": []}
    if len(f) <= target_faces:
        stats.update(simplified=False, reason="already within the face budget", faces=len(f))
        return SimplifyResult(v, f, labels, stats)
    vol0 = mesh_volume(v, f)
    topo0 = mesh_topology(f)
    genus0, n_components0 = topo0.genus, topo0.n_components
    target = int(target_faces)
    while target < len(f):
        pv, pf = fast_simplification.simplify(v, f.astype(np.int32), target_count=target)
        attempt = {"target": target, "faces": len(pf)}
        stats["attempts"].append(attempt)
        done = _finish(pv, pf)
        if done is None:
            # Quadric collapses can fold faces onto each other; a light repair often fixes it.
            try:
                done = _finish(*_pymeshlab_repair(np.asarray(pv, dtype=np.float64), np.asarray(pf)))
            except Exception:  # pymeshlab's own errors: treat as a failed attempt
                done = None
            attempt["repaired"] = done is not None
        if done is None:
            attempt["rejected"] = "not closed and manifold"
        else:
            nv, nf = done
            change = abs(mesh_volume(nv, nf) - vol0) / vol0
            attempt["volume_change"] = round(float(change), 5)
            t = mesh_topology(nf)
            if change > max_volume_change:
                attempt["rejected"] = "volume changed too much"
            elif t.n_components > n_components0:
                attempt["rejected"] = "split into more components"
            else:
                stats.update(simplified=True, faces=len(nf), genus_before=genus0, genus_after=t.genus)
                return SimplifyResult(nv, nf, transfer_face_labels(v, f, labels, nv, nf), stats)
        target *= 2
    stats.update(simplified=False, reason="every attempt broke the mesh; kept unsimplified", faces=len(f))
    return SimplifyResult(v, f, labels, stats)
