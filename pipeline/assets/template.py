"""The template's mesh as the assets stage deforms it (`template_mesh`): prepared once per template.

"remeshed" (the default): the template's own mesh at full resolution (its input mesh, where preprocessing
kept it; else its simplified mesh) remeshed to even, well-shaped faces (`pipeline.geometry.remesh_isotropic`,
edges `edge` x the diagonal); "full": its input mesh as it is; "simplified": the simplified mesh the space
was trained on (the behaviour before issue 22). A remesh that fails, or opens a closed mesh, keeps the
template's own mesh and says why (`PreparedTemplate.note`, which the asset's QA row carries).
`template_key` is what the prepared mesh depends on: the source mesh's checksum, the options, the library's
version.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from pipeline.files import content_key
from pipeline.geometry.remesh import remesh_isotropic, remesh_library

TEMPLATE_MESHES = ("remeshed", "full", "simplified")
TEMPLATE_VERSION = "2"  # raised when the preparation changes (2: the volume guard at 5%, was 2%)
REMESH_ITERATIONS = 6


@dataclass(frozen=True)
class SourceMesh:
    """One of the template's meshes: vertices (V, 3), faces (F, 3), face labels (F,)."""

    vertices: np.ndarray
    faces: np.ndarray
    face_labels: np.ndarray

    def checksum(self) -> str:
        h = hashlib.sha256()
        for a, dtype in ((self.vertices, np.float64), (self.faces, np.int64), (self.face_labels, np.int32)):
            arr = np.ascontiguousarray(a, dtype=dtype)
            h.update(str(arr.shape).encode())
            h.update(arr.tobytes())
        return h.hexdigest()


@dataclass(frozen=True)
class PreparedTemplate:
    """The mesh an asset deforms: `mesh` says what it is ("remeshed", "full" or "simplified"); `note` why it
    is not what `template_mesh` asked for ("" when it is)."""

    vertices: np.ndarray  # (V, 3) float64, the template's normalised frame
    faces: np.ndarray  # (F, 3) int64
    face_labels: np.ndarray  # (F,) int32
    mesh: str
    note: str = ""
    faces_before: int = 0  # of the mesh it was prepared from


def source_mesh(simplified: SourceMesh, full: SourceMesh | None) -> tuple[str, SourceMesh]:
    """The template's own mesh at the best resolution kept: ("full", its input mesh) or ("simplified", ...)."""
    return ("full", full) if full is not None else ("simplified", simplified)


def template_key(how: str, edge: float, simplified: SourceMesh, full: SourceMesh | None) -> str:
    """What the prepared mesh depends on: the source mesh's checksum, the options and (remeshed) the
    library and its version."""
    which, src = source_mesh(simplified, full) if how != "simplified" else ("simplified", simplified)
    library = remesh_library() if how == "remeshed" else ""
    options = {"edge": edge, "iterations": REMESH_ITERATIONS} if how == "remeshed" else {}
    return content_key("template", TEMPLATE_VERSION, how, which, src.checksum(), options, library)


def prepare_template(
    how: str, simplified: SourceMesh, full: SourceMesh | None, edge: float = 0.02, name: str = "template"
) -> PreparedTemplate:
    """The template's mesh for `template_mesh` = `how` (see the module docstring)."""
    if how not in TEMPLATE_MESHES:
        raise ValueError(f"template_mesh: {how!r} is not one of {list(TEMPLATE_MESHES)}")
    if how == "simplified":
        s = simplified
        return PreparedTemplate(s.vertices, s.faces, s.face_labels, "simplified", "", len(s.faces))
    which, src = source_mesh(simplified, full)
    note = "" if which == "full" else "no input mesh kept: its simplified mesh"
    if how == "full":
        return PreparedTemplate(src.vertices, src.faces, src.face_labels, which, note, len(src.faces))
    done = remesh_isotropic(
        src.vertices, src.faces, src.face_labels, edge=edge, iterations=REMESH_ITERATIONS, source=name
    )
    if not done.remeshed:
        reason = f"{done.reason}; its {'input' if which == 'full' else 'simplified'} mesh kept"
        return PreparedTemplate(src.vertices, src.faces, src.face_labels, which, reason, len(src.faces))
    note = "" if which == "full" else "remeshed from its simplified mesh (no input mesh kept)"
    return PreparedTemplate(done.vertices, done.faces, done.face_labels, "remeshed", note, len(src.faces))
