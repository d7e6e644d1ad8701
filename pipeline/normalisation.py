"""The frame of every shape of a catalog: its rigid pre-alignment and its normalisation to the unit cube.

A shape's frame maps its original coordinates x to the normalised ones every stage uses:

    normalised = (R x - center) * scale          (R a proper rotation, center in rotated coordinates)

and its 4x4 inverse (`Frame.to_original`) is kept in the shape's record, so that every output maps back.
Frames are decided per catalog, from a small survey of each input mesh (`survey_mesh`: area-uniform
points, its extreme points, its surface area and centroid), before any shape is processed:

- alignment (`align`): the rotations of `pipeline.alignment.align_catalog` (up axis and facing made
  consistent, mirror-free) are applied; with alignment off they are computed anyway, and the shapes that
  look inconsistently oriented are named in a warning. When every shape shares one connectivity (posed
  scans of one template, registrations), the rotations come from corresponding vertices, which tell the
  front of a standing body from its back; otherwise from the Chamfer distance to the catalog's medoid;
- scale (`scale`):
    bbox     each shape's own bounding box: centred, longest side 1 (Occupancy Networks; today's default);
    catalog  one scale for the whole catalog (relative sizes kept), each shape centred on its bounding box;
    area     pose-robust: every shape scaled to the same surface area and centred on its area centroid,
             so that one body in different poses keeps one size and one centre (a raised arm changes
             the bounding box, not the surface area).
  With `catalog` and `area`, the common factor is chosen so that the catalog's largest shape fits the unit
  cube, rounded down to a step of 2^(1/8) (9%): a new shape changes every frame (and reprocesses every
  shape) only when it is larger than that slack.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from pipeline.alignment import CatalogAlignment, align_catalog, describe_rotation
from pipeline.geometry import face_areas, sample_surface

SCALE_MODES = ("bbox", "catalog", "area")
SURVEY_POINTS = 1024
#: Vertices kept at fixed indices (the same ones of every mesh of one connectivity: corresponding points).
SURVEY_VERTICES = 2048
#: Catalog-wide scale factors are rounded down to a power of this step (see the module doc).
SCALE_STEP = 2.0 ** (1.0 / 8.0)
_HULL_MAX_POINTS = 200_000


@dataclass(frozen=True)
class Survey:
    """What deciding a shape's frame needs of its input mesh (original coordinates)."""

    points: np.ndarray  # (N, 3) area-uniform surface points
    hull: np.ndarray  # (H, 3) extreme points: every direction's extent is theirs
    area: float
    centroid: np.ndarray  # (3,) area-weighted centroid of the surface
    vertices: np.ndarray  # (K, 3) the vertices at `vertex_sample(V)`
    connectivity: str  # sha256 of the vertex count and the faces: equal for meshes of one connectivity

    def arrays(self) -> dict[str, np.ndarray]:
        return {"points": self.points, "hull": self.hull, "centroid": self.centroid, "vertices": self.vertices}


def connectivity_key(n_vertices: int, faces: np.ndarray) -> str:
    """Equal for two meshes exactly when they have the same vertex count and the same faces."""
    digest = hashlib.sha256(f"{int(n_vertices)}:".encode())
    digest.update(np.ascontiguousarray(faces, dtype=np.int64).tobytes())
    return digest.hexdigest()


def vertex_sample(n_vertices: int, n: int = SURVEY_VERTICES) -> np.ndarray:
    """Fixed vertex indices (evenly spread over the file's order): the same for every mesh of V vertices."""
    return np.unique(np.linspace(0, n_vertices - 1, min(n, n_vertices)).round().astype(np.int64))


def survey_mesh(vertices: np.ndarray, faces: np.ndarray, n_points: int = SURVEY_POINTS, source: str = "mesh") -> Survey:
    """The survey of one mesh (vertices (V, 3), faces (F, 3)): deterministic."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    used = v[np.unique(f)]
    areas = face_areas(v, f)
    area = float(areas.sum())
    centroid = (v[f].mean(axis=1) * areas[:, None]).sum(axis=0) / area if area > 0 else used.mean(axis=0)
    points = sample_surface(v, f, n_points, np.random.default_rng(0), source=source).points
    return Survey(
        points.astype(np.float64),
        extreme_points(used),
        area,
        np.asarray(centroid, np.float64),
        v[vertex_sample(len(v))],
        connectivity_key(len(v), f),
    )


def extreme_points(points: np.ndarray) -> np.ndarray:
    """The convex hull's vertices (a flat or tiny set: the points themselves, subsampled when huge)."""
    p = np.asarray(points, dtype=np.float64)
    try:
        return p[ConvexHull(p).vertices]
    except (QhullError, ValueError):
        if len(p) > _HULL_MAX_POINTS:
            p = p[np.random.default_rng(0).choice(len(p), _HULL_MAX_POINTS, replace=False)]
        return p


@dataclass(frozen=True)
class Frame:
    """normalised = (R x - center) * scale, for original coordinates x."""

    rotation: np.ndarray  # (3, 3) proper rotation
    center: np.ndarray  # (3,) in rotated coordinates
    scale: float

    def apply(self, points: np.ndarray) -> np.ndarray:
        return (np.asarray(points, np.float64) @ self.rotation.T - self.center) * self.scale

    def to_original(self) -> list[list[float]]:
        """4x4 (row-major, column vectors) taking normalised coordinates back: x = R^T (n / scale + center)."""
        m = np.eye(4)
        m[:3, :3] = self.rotation.T / self.scale
        m[:3, 3] = self.rotation.T @ self.center
        return m.tolist()

    def to_dict(self) -> dict:
        return {
            "rotation": np.round(self.rotation, 12).tolist(),
            "center": np.round(self.center, 12).tolist(),
            "scale": float(f"{self.scale:.12g}"),
        }

    @classmethod
    def from_dict(cls, data: Mapping) -> Frame:
        return cls(
            np.asarray(data["rotation"], np.float64), np.asarray(data["center"], np.float64), float(data["scale"])
        )

    def key(self) -> str:
        """Stable text of the frame (part of the shape's cache key)."""
        return json.dumps(self.to_dict(), sort_keys=True)


def bbox_frame(vertices: np.ndarray, rotation: np.ndarray | None = None) -> Frame:
    """The frame of one shape's own bounding box after `rotation` (Occupancy Networks' unit cube)."""
    r = np.eye(3) if rotation is None else np.asarray(rotation, np.float64)
    turned = np.asarray(vertices, np.float64) @ r.T
    lo, hi = turned.min(axis=0), turned.max(axis=0)
    extent = float((hi - lo).max())
    if not extent > 0:
        raise ValueError("cannot normalise a mesh of zero extent")
    return Frame(r, (lo + hi) / 2.0, 1.0 / extent)


@dataclass(frozen=True)
class CatalogFrames:
    """Every surveyed shape's frame, and what the alignment found."""

    frames: dict[str, Frame]
    scale_mode: str
    aligned: bool  # the rotations are applied (else: identity, and `turned` is only a warning)
    reference: str = ""  # the shape every other was aligned to (the catalog's medoid)
    turned: dict[str, str] = field(default_factory=dict)  # id -> its turn ("90 deg about x"), applied or not

    def summary(self) -> dict:
        return {
            "aligned": self.aligned,
            "normalise": self.scale_mode,
            "reference": self.reference,
            "turned": dict(sorted(self.turned.items())),
        }

    def to_dict(self) -> dict:
        return {**self.summary(), "frames": {sid: f.to_dict() for sid, f in sorted(self.frames.items())}}

    @classmethod
    def from_dict(cls, data: Mapping) -> CatalogFrames:
        frames = {sid: Frame.from_dict(f) for sid, f in data.get("frames", {}).items()}
        return cls(frames, data["normalise"], data["aligned"], data.get("reference", ""), dict(data.get("turned", {})))

    def warning(self) -> str:
        """With alignment off: the shapes that look inconsistently oriented, named; otherwise ""."""
        if self.aligned or not self.turned:
            return ""
        named = ", ".join(f"{sid} ({turn})" for sid, turn in sorted(self.turned.items())[:12])
        more = f" and {len(self.turned) - 12} more" if len(self.turned) > 12 else ""
        return (
            f"{len(self.turned)} shape(s) look inconsistently oriented against {self.reference}: {named}{more}; "
            "`preprocess: {align: true}` turns them"
        )


def _align_points(survey: Survey, corresponding: bool) -> np.ndarray:
    """Survey points (or its vertices, when they correspond across the catalog) centred on the centroid and
    of unit RMS radius: alignment compares shapes, not sizes."""
    p = (survey.vertices if corresponding else survey.points) - survey.centroid
    return p / max(float(np.sqrt((p**2).sum(axis=1).mean())), 1e-12)


def _round_down(scale: float) -> float:
    return SCALE_STEP ** math.floor(math.log(scale, SCALE_STEP) + 1e-9)


def catalog_frames(
    surveys: Mapping[str, Survey],
    scale: str = "bbox",
    align: bool = True,
    up_axis: str = "y",
    reference: str | None = None,
) -> CatalogFrames:
    """The frame of every surveyed shape (see the module doc). `reference`: keep aligning to this shape
    when it is among the surveys (a later run of the same catalog), instead of choosing the medoid anew."""
    if scale not in SCALE_MODES:
        raise ValueError(f"scale must be one of {list(SCALE_MODES)}, got {scale!r}")
    ids = sorted(surveys)
    alignment = CatalogAlignment("", {})
    if len(ids) >= 2:
        shared = len({surveys[sid].connectivity for sid in ids}) == 1
        points = {sid: _align_points(surveys[sid], shared) for sid in ids}
        alignment = align_catalog(
            points,
            up_axis,
            reference=reference if reference in points else None,
            corresponding=shared,
            n_points=SURVEY_VERTICES,
        )
    turned = {sid: describe_rotation(r.rotation) for sid, r in alignment.shapes.items() if r.turned}
    rotations = {sid: alignment.shapes[sid].rotation if align and sid in alignment.shapes else np.eye(3) for sid in ids}
    frames = {sid: bbox_frame(surveys[sid].hull, rotations[sid]) for sid in ids}
    if scale != "bbox" and ids:
        if scale == "area":
            centers = {sid: rotations[sid] @ surveys[sid].centroid for sid in ids}
            relative = {sid: 1.0 / math.sqrt(surveys[sid].area) for sid in ids}
        else:
            centers = {sid: frames[sid].center for sid in ids}
            relative = dict.fromkeys(ids, 1.0)
        # the largest half-extent from the centre, per unit of relative scale: the catalog's factor fits it
        half = {sid: float(np.abs(surveys[sid].hull @ rotations[sid].T - centers[sid]).max()) for sid in ids}
        common = _round_down(min(0.5 / (half[sid] * relative[sid]) for sid in ids))
        frames = {sid: Frame(rotations[sid], centers[sid], common * relative[sid]) for sid in ids}
    # as the manifest keeps them: a frame read back is the frame computed, to the bit
    frames = {sid: Frame.from_dict(frame.to_dict()) for sid, frame in frames.items()}
    return CatalogFrames(frames, scale, align, alignment.reference, turned)
