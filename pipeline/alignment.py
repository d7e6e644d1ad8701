"""Rigid pre-alignment of a catalog: up-axis and facing made consistent (issue: correspondence on real
collections).

Real collections come in mixed orientations (y-up and z-up furniture, figures turned about the vertical).
A deformation space can absorb that only by spending its capacity on rotations, so shapes are rotated
rigidly, before training, onto a common reference: the catalog's medoid shape. For each shape:

1. the best of the 24 proper axis-aligned rotations (the rotation group of the cube: every choice of up
   axis and facing, never a mirror), scored by the symmetric Chamfer distance to the reference;
2. a small refinement of the facing: a turn about the up axis (default y) within +-50 degrees, searched
   on a 2-degree grid (a little over half the step between two cube rotations: any turn about the up
   axis is recovered). Only about the up axis: objects stand on the ground, and a free rigid refinement
   (ICP) between two DIFFERENT shapes tilts them by several degrees to match, say, a more reclined back
   (measured on the procedural chairs: 6-9 degree spurious tilts for a 6% lower Chamfer).
Each step is kept only when it lowers the Chamfer distance clearly (KEEP_MARGIN, REFINE_MARGIN), so a
consistent catalog is left exactly as it came.

Shapes are expected centred at the origin (as the unit-cube normalisation leaves them); translations are
not estimated, and the caller recentres after rotating. Everything is numpy + scipy, on point samples.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

#: A candidate is preferred over keeping the shape as it is only when it lowers the Chamfer distance by
#: more than this factor (near-symmetric shapes, tables say, then keep their orientation).
KEEP_MARGIN = 0.9
#: The turn about the up axis is kept only when it lowers the Chamfer distance below this factor of the
#: coarse choice's: shapes that already match get no arbitrary few-degree turn.
REFINE_MARGIN = 0.9
AXES = {"x": 0, "y": 1, "z": 2}


def cube_rotations() -> np.ndarray:
    """The 24 proper rotations that map the coordinate axes onto themselves: (24, 3, 3), identity first."""
    mats = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            m = np.zeros((3, 3))
            for row, (col, sign) in enumerate(zip(perm, signs, strict=True)):
                m[row, col] = sign
            if np.linalg.det(m) > 0:
                mats.append(m)
    mats.sort(key=lambda m: -np.trace(m))  # identity (trace 3) first
    return np.stack(mats)


def rotation_angle_deg(r: np.ndarray) -> float:
    """Angle of a rotation matrix in degrees (0 for the identity)."""
    return float(np.degrees(np.linalg.norm(Rotation.from_matrix(r).as_rotvec())))


def describe_rotation(r: np.ndarray) -> str:
    """A short human description: 'none', '90 deg about x', or '120 deg about (0.58, 0.58, 0.58)'."""
    rv = Rotation.from_matrix(r).as_rotvec()
    angle = float(np.degrees(np.linalg.norm(rv)))
    if angle < 0.5:
        return "none"
    axis = rv / np.linalg.norm(rv)
    for k, name in enumerate("xyz"):
        if abs(abs(axis[k]) - 1.0) < 1e-3:
            return f"{angle * np.sign(axis[k]):.0f} deg about {name}"
    return f"{angle:.0f} deg about ({axis[0]:.2f}, {axis[1]:.2f}, {axis[2]:.2f})"


def _chamfer(a: np.ndarray, tree_b: cKDTree, b: np.ndarray, tree_a: cKDTree | None = None) -> float:
    """Symmetric mean (unsquared) nearest-neighbour distance between point sets a and b."""
    d_ab = tree_b.query(a)[0]
    d_ba = (tree_a or cKDTree(a)).query(b)[0]
    return 0.5 * (float(d_ab.mean()) + float(d_ba.mean()))


def kabsch(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The proper rotation R (det +1) minimising sum |R s_i - t_i|^2 over matched pairs (both (N, 3),
    about the origin)."""
    h = source.T @ target
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    return vt.T @ np.diag([1.0, 1.0, d]) @ u.T


@dataclass(frozen=True)
class AlignResult:
    """How one shape is turned onto the reference: points_aligned = points @ rotation.T."""

    rotation: np.ndarray  # (3, 3) proper rotation
    candidate: int  # index into cube_rotations() of the coarse choice (0: as it came)
    chamfer_as_is: float  # symmetric Chamfer to the reference before turning
    chamfer_aligned: float  # and after

    @property
    def turned(self) -> bool:
        return rotation_angle_deg(self.rotation) > 1.0


def about_axis(axis: int, degrees: float) -> np.ndarray:
    """Rotation by `degrees` about coordinate axis `axis` (0, 1, 2)."""
    rv = np.zeros(3)
    rv[axis] = np.radians(degrees)
    return Rotation.from_rotvec(rv).as_matrix()


def align_to(
    points: np.ndarray,
    reference: np.ndarray,
    up_axis: str = "y",
    max_turn_deg: float = 50.0,
    turn_step_deg: float = 2.0,
) -> AlignResult:
    """Turn `points` (N, 3) onto `reference` (M, 3), both centred: the best cube rotation, then the best turn
    about the up axis within +-max_turn_deg (see the module doc)."""
    if up_axis not in AXES:
        raise ValueError(f"up_axis must be one of {sorted(AXES)}, got {up_axis!r}")
    p = np.asarray(points, dtype=np.float64)
    q = np.asarray(reference, dtype=np.float64)
    cands = cube_rotations()
    tree_q = cKDTree(q)
    scores = [_chamfer(p @ r.T, tree_q, q) for r in cands]
    as_is = scores[0]
    best = int(np.argmin(scores))
    if best != 0 and scores[best] > KEEP_MARGIN * as_is:
        best = 0  # not clearly better than leaving the shape as it is
    r, aligned = cands[best], scores[best]
    n = int(round(max_turn_deg / turn_step_deg))
    turns = [about_axis(AXES[up_axis], k * turn_step_deg) @ cands[best] for k in range(-n, n + 1) if k]
    turn_scores = [_chamfer(p @ t.T, tree_q, q) for t in turns]
    if turns and min(turn_scores) < REFINE_MARGIN * aligned:
        k = int(np.argmin(turn_scores))
        r, aligned = turns[k], turn_scores[k]
    return AlignResult(rotation=r, candidate=best, chamfer_as_is=as_is, chamfer_aligned=aligned)


#: Share of corresponding points (the best-matching ones) a turn is fitted to and scored on: an articulated
#: body's moved limbs are left out, its torso and the limbs that stayed decide its facing.
TRIM = 0.7


def _trimmed_distance(p: np.ndarray, q: np.ndarray) -> float:
    d = np.sort(np.linalg.norm(p - q, axis=1))
    return float(d[: max(1, int(TRIM * len(d)))].mean())


def _best_turn(p: np.ndarray, q: np.ndarray, up: int) -> np.ndarray:
    """The turn about axis `up` that best takes corresponding points p onto q (both (N, 3), centred),
    fitted on the best-matching TRIM share of the points (three rounds)."""
    a, b = (k for k in range(3) if k != up)
    keep = np.arange(len(p))
    turn = np.eye(3)
    for _ in range(3):
        pk, qk = p[keep], q[keep]
        angle = np.degrees(
            np.arctan2(
                (pk[:, a] * qk[:, b] - pk[:, b] * qk[:, a]).sum(), (pk[:, a] * qk[:, a] + pk[:, b] * qk[:, b]).sum()
            )
        )
        turn = min((about_axis(up, angle), about_axis(up, -angle)), key=lambda t: _trimmed_distance(pk @ t.T, qk))
        residual = np.linalg.norm(p @ turn.T - q, axis=1)
        keep = np.argsort(residual)[: max(3, int(TRIM * len(p)))]
    return turn


def align_corresponding(points: np.ndarray, reference: np.ndarray, up_axis: str = "y") -> AlignResult:
    """Turn `points` (N, 3) onto `reference` (N, 3) when point k of one corresponds to point k of the other
    (shapes that share connectivity): for every cube rotation, the best turn about the up axis, fitted to
    the corresponding points (`_best_turn`); scored by their trimmed mean distance. Kept only when clearly
    better than leaving the shape as it is (KEEP_MARGIN), like `align_to`."""
    if up_axis not in AXES:
        raise ValueError(f"up_axis must be one of {sorted(AXES)}, got {up_axis!r}")
    p = np.asarray(points, np.float64) - np.mean(points, axis=0)
    q = np.asarray(reference, np.float64) - np.mean(reference, axis=0)
    if p.shape != q.shape:
        raise ValueError(f"corresponding point sets differ in shape: {p.shape} vs {q.shape}")
    up = AXES[up_axis]
    cands = [_best_turn(p @ c.T, q, up) @ c for c in cube_rotations()]
    scores = [_trimmed_distance(p @ r.T, q) for r in cands]
    as_is = _trimmed_distance(p, q)
    best = int(np.argmin(scores))
    if scores[best] > KEEP_MARGIN * as_is:
        return AlignResult(np.eye(3), 0, as_is, as_is)
    return AlignResult(cands[best], nearest_cube_rotation(cands[best]), as_is, scores[best])


def medoid(point_sets: Sequence[np.ndarray], corresponding: bool = False) -> int:
    """Index of the set with the smallest summed distance to all others: symmetric Chamfer, or (sets of
    corresponding points) the mean distance between corresponding points, each set centred."""
    n = len(point_sets)
    if corresponding:
        centred = [np.asarray(p, np.float64) - np.mean(p, axis=0) for p in point_sets]
        dist = lambda i, j: float(np.linalg.norm(centred[i] - centred[j], axis=1).mean())  # noqa: E731
    else:
        trees = [cKDTree(np.asarray(p, dtype=np.float64)) for p in point_sets]
        dist = lambda i, j: _chamfer(point_sets[i], trees[j], point_sets[j], trees[i])  # noqa: E731
    total = np.zeros(n)
    for i in range(n):
        for j in range(i + 1, n):
            d = dist(i, j)
            total[i] += d
            total[j] += d
    return int(np.argmin(total))


def subsample(points: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """At most n points of a set, drawn without replacement (seeded)."""
    p = np.asarray(points, dtype=np.float64)
    if len(p) <= n:
        return p
    return p[np.random.default_rng(seed).choice(len(p), n, replace=False)]


@dataclass(frozen=True)
class CatalogAlignment:
    """The reference shape and each shape's rotation onto it."""

    reference: str
    shapes: dict[str, AlignResult]

    def turned(self) -> list[str]:
        """Ids of the shapes that were (or would be) turned, sorted."""
        return sorted(sid for sid, r in self.shapes.items() if r.turned)


def nearest_cube_rotation(r: np.ndarray) -> int:
    """Index into cube_rotations() of the axis-aligned rotation nearest r."""
    return int(np.argmax([np.trace(c.T @ r) for c in cube_rotations()]))


def align_catalog(
    point_sets: Mapping[str, np.ndarray],
    up_axis: str = "y",
    n_points: int = 1024,
    medoid_pool: int = 32,
    seed: int = 0,
    reference: str | None = None,
    corresponding: bool = False,
) -> CatalogAlignment:
    """Rotations that turn every shape onto the catalog's medoid shape, in the majority's frame.

    With `corresponding`, point k of every set corresponds to point k of every other (shapes that share
    connectivity: the same vertices of each): shapes are turned by `align_corresponding`, which cannot
    confuse the front and the back of a near-symmetric body as the Chamfer distance can; otherwise by
    `align_to` (Chamfer).

    The medoid is chosen among at most `medoid_pool` shapes (seeded) as they come, unless `reference` names
    the shape to align to (a catalog keeps its reference from run to run). Every shape is aligned to it;
    then the whole catalog is turned so that the orientation most shapes came in is kept: when the medoid
    itself came in a minority orientation (a z-up chair among y-up ones), the majority stays as it was and
    the minority, the medoid included, is turned."""
    ids = sorted(point_sets)
    if not ids:
        return CatalogAlignment(reference="", shapes={})
    # the same draw for sets of the same size: corresponding points stay corresponding
    pts = {sid: subsample(point_sets[sid], n_points, seed) for sid in ids}
    rng = np.random.default_rng(seed)
    pool = ids if len(ids) <= medoid_pool else sorted(rng.choice(ids, medoid_pool, replace=False).tolist())
    ref = reference if reference in pts else pool[medoid([pts[s] for s in pool], corresponding)]
    align = align_corresponding if corresponding else align_to
    results = {sid: align(pts[sid], pts[ref], up_axis) for sid in ids}
    classes = [nearest_cube_rotation(r.rotation) for r in results.values()]
    counts = np.bincount(classes, minlength=24)
    frame = cube_rotations()[int(np.argmax(counts))].T  # undo the majority's turn (ties: the lowest index)
    shapes = {}
    for sid, res in results.items():
        r = frame @ res.rotation
        shapes[sid] = AlignResult(r, res.candidate, res.chamfer_as_is, res.chamfer_aligned)
    return CatalogAlignment(reference=ref, shapes=shapes)
