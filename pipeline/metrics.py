"""Reconstruction metrics with the conventions of Occupancy Networks (the paper's Table 1).

Every function here is pure numpy (plus scipy's cKDTree) and works in the normalised frame of the
shapes: the unit cube [-0.5, 0.5]^3, occupancy points uniform in the cube padded by ``padding`` on
each side (OccNet: 0.1). See MODEL.md, "Metric conventions":

- Chamfer-L1 = 0.5 (accuracy + completeness), each a mean UNSQUARED nearest-neighbour distance
  (accuracy: predicted points to ground truth, completeness: ground truth to prediction). The paper's
  Table 1 prints 10 x this value; both are reported, the scaled one as ``chamfer_l1_x10``.
- Normal consistency = mean |n_pred . n_gt| over nearest neighbours, both ways, averaged.
- Volumetric IoU on occupancy points, inside/outside by the generalised winding number.
- An empty or failed prediction gets explicit worst-case scores (``MeshScores.worst``), never dropped.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial import cKDTree

from pipeline.errors import InvalidMeshError

# cKDTree queries use every core the process may use; 100k x 100k takes ~0.2 s on 2 cores.
KDTREE_WORKERS = -1

# OccNet's evaluation cube: [-0.5 - p/2, 0.5 + p/2]^3 with p = 0.1.
DEFAULT_PADDING = 0.1

# The paper's Table 1 means (10 x Chamfer-L1, IoU, normal consistency), for README tables.
PAPER_TABLE1 = {
    "ShapeFlow": {"chamfer_l1_x10": 0.1378, "iou": 0.5730, "normal_consistency": 0.7908},
    "OccNet": {"chamfer_l1_x10": 0.1077, "iou": 0.7233, "normal_consistency": 0.8699},
    "DMC": {"chamfer_l1_x10": 0.1328, "iou": 0.6398, "normal_consistency": 0.8235},
    "3D-R2N2": {"chamfer_l1_x10": 0.1775, "iou": 0.5449, "normal_consistency": 0.6708},
}


def worst_chamfer_l1(padding: float = DEFAULT_PADDING) -> float:
    """Worst-case Chamfer-L1: the diagonal of the padded evaluation cube, sqrt(3) (1 + padding).

    No nearest-neighbour distance between two point sets inside the padded cube can exceed it, so a
    missing prediction scores at least as badly as any real one. (OccNet uses sqrt(3), the diagonal of
    the unpadded cube; ours also bounds predictions that reach into the padding.)
    """
    return math.sqrt(3.0) * (1.0 + padding)


# ---------------------------------------------------------------------------------------------------
# Surface sampling and volume


def _triangles(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"expected vertices (V, 3) and faces (F, 3), got {v.shape} and {f.shape}")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"face indices out of range for {len(v)} vertices")
    return v[f]


def sample_surface(
    vertices: np.ndarray, faces: np.ndarray, n: int, seed: int = 0, source: str = "mesh"
) -> tuple[np.ndarray, np.ndarray]:
    """Sample ``n`` points uniformly by area on a triangle mesh.

    vertices (V, 3), faces (F, 3) -> points (n, 3) float64 and unit face normals (n, 3) (the normal of
    the face each point lies on, oriented as the faces are wound). Deterministic for a seed. Raises
    InvalidMeshError naming ``source`` when the mesh has no area or is not finite.
    """
    tri = _triangles(vertices, faces)
    if len(tri) == 0:
        raise InvalidMeshError(source, "mesh has no faces to sample")
    if not np.isfinite(tri).all():
        raise InvalidMeshError(source, "mesh has non-finite vertex coordinates")
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area2 = np.linalg.norm(cross, axis=1)
    cdf = np.cumsum(area2)
    if not cdf[-1] > 0:
        raise InvalidMeshError(source, "mesh has zero surface area")
    rng = np.random.default_rng(seed)
    # side="right" never picks a zero-area face: its cdf value equals its predecessor's.
    idx = np.searchsorted(cdf, rng.random(n) * cdf[-1], side="right")
    idx = np.minimum(idx, len(cdf) - 1)
    u, v = rng.random((2, n))
    su = np.sqrt(u)
    # sqrt on one coordinate makes the barycentric draw uniform over the triangle.
    w = np.stack([1.0 - su, su * (1.0 - v), su * v], axis=1)
    points = np.einsum("nk,nkd->nd", w, tri[idx])
    normals = cross[idx] / area2[idx, None]
    return points, normals


# ---------------------------------------------------------------------------------------------------
# Point-set metrics


def _check_points(points: np.ndarray, name: str) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise ValueError(f"{name}: expected a non-empty (N, 3) array, got shape {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError(f"{name}: contains non-finite values")
    return p


def _nearest_both_ways(pred: np.ndarray, gt: np.ndarray):
    """(distance, index) of each pred point's nearest gt point, and of each gt point's nearest pred."""
    d_pg, i_pg = cKDTree(gt).query(pred, workers=KDTREE_WORKERS)
    d_gp, i_gp = cKDTree(pred).query(gt, workers=KDTREE_WORKERS)
    return d_pg, i_pg, d_gp, i_gp


def _chamfer_from(d_pg: np.ndarray, d_gp: np.ndarray) -> dict[str, float]:
    accuracy, completeness = float(d_pg.mean()), float(d_gp.mean())
    cd = 0.5 * (accuracy + completeness)
    return {"accuracy": accuracy, "completeness": completeness, "chamfer_l1": cd, "chamfer_l1_x10": 10 * cd}


def _nc_from(n_pred: np.ndarray, n_gt: np.ndarray, i_pg: np.ndarray, i_gp: np.ndarray) -> float:
    n_pred, n_gt = _unit(n_pred), _unit(n_gt)
    acc = np.abs(np.einsum("ij,ij->i", n_pred, n_gt[i_pg])).mean()
    comp = np.abs(np.einsum("ij,ij->i", n_gt, n_pred[i_gp])).mean()
    return float(0.5 * (acc + comp))


def _unit(normals: np.ndarray) -> np.ndarray:
    n = np.asarray(normals, dtype=np.float64)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    # A zero normal carries no direction: it scores 0 instead of dividing by zero.
    return np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)


def _check_normals(normals: np.ndarray, points: np.ndarray, name: str) -> np.ndarray:
    n = np.asarray(normals, dtype=np.float64)
    if n.shape != points.shape:
        raise ValueError(f"{name}: shape {n.shape} does not match its points {points.shape}")
    return n


def chamfer_l1(points_pred: np.ndarray, points_gt: np.ndarray) -> dict[str, float]:
    """Chamfer-L1 between two point sets (N, 3) and (M, 3), OccNet convention.

    Returns accuracy (mean distance pred -> nearest gt), completeness (gt -> nearest pred),
    chamfer_l1 = 0.5 (accuracy + completeness) and chamfer_l1_x10 = 10 x chamfer_l1, the scale the
    paper's Table 1 prints. Distances are unsquared, in the units of the inputs.
    """
    pred = _check_points(points_pred, "points_pred")
    gt = _check_points(points_gt, "points_gt")
    d_pg, _, d_gp, _ = _nearest_both_ways(pred, gt)
    return _chamfer_from(d_pg, d_gp)


def normal_consistency(
    points_pred: np.ndarray, normals_pred: np.ndarray, points_gt: np.ndarray, normals_gt: np.ndarray
) -> float:
    """Mean |n_pred . n_gt| over nearest neighbours, pred -> gt and gt -> pred, averaged (in [0, 1]).

    Normals (N, 3)/(M, 3) need not be unit. The absolute value makes it blind to orientation (OccNet
    convention): flipped normals score 1.
    """
    pred = _check_points(points_pred, "points_pred")
    gt = _check_points(points_gt, "points_gt")
    n_pred = _check_normals(normals_pred, pred, "normals_pred")
    n_gt = _check_normals(normals_gt, gt, "normals_gt")
    _, i_pg, _, i_gp = _nearest_both_ways(pred, gt)
    return _nc_from(n_pred, n_gt, i_pg, i_gp)


def point_metrics(
    points_pred: np.ndarray, normals_pred: np.ndarray, points_gt: np.ndarray, normals_gt: np.ndarray
) -> dict[str, float]:
    """``chamfer_l1``'s dict plus ``normal_consistency``, from one pair of nearest-neighbour queries."""
    pred = _check_points(points_pred, "points_pred")
    gt = _check_points(points_gt, "points_gt")
    n_pred = _check_normals(normals_pred, pred, "normals_pred")
    n_gt = _check_normals(normals_gt, gt, "normals_gt")
    d_pg, i_pg, d_gp, i_gp = _nearest_both_ways(pred, gt)
    return {**_chamfer_from(d_pg, d_gp), "normal_consistency": _nc_from(n_pred, n_gt, i_pg, i_gp)}


def volumetric_iou(occ_pred: np.ndarray, occ_gt: np.ndarray) -> float:
    """Intersection over union of two boolean occupancy arrays of the same shape.

    Both empty counts as perfect agreement (1.0): there is nothing to disagree on.
    """
    a = np.asarray(occ_pred, dtype=bool)
    b = np.asarray(occ_gt, dtype=bool)
    if a.shape != b.shape:
        raise ValueError(f"occupancy shapes differ: {a.shape} vs {b.shape}")
    union = np.count_nonzero(a | b)
    if union == 0:
        return 1.0
    return float(np.count_nonzero(a & b) / union)


# ---------------------------------------------------------------------------------------------------
# Inside test: generalised winding number, with a Barnes-Hut style tree (Barill et al. 2018, "Fast
# winding numbers for soups and clouds", to second order). Brute force costs points x faces solid
# angles (100k points x 4k faces: ~2 minutes in numpy); the tree evaluates distant clusters of
# triangles by a series expansion and only near ones exactly.


@dataclass(frozen=True)
class _WindingTree:
    tri: np.ndarray  # (F, 3, 3) triangles, leaf-contiguous order
    center: np.ndarray  # (K, 3) area-weighted centroid of each node
    radius: np.ndarray  # (K,) radius of a ball around center holding all the node's triangles
    dipole: np.ndarray  # (K, 3) sum of area-weighted normals (area x unit normal)
    quad: np.ndarray  # (K, 9) T_ij = sum over faces of area normal_i x integral of (y - center)_j
    octo: np.ndarray  # (K, 27) C_ijk = sum of area normal_i x integral of (y - c)_j (y - c)_k / area
    quad_trace: np.ndarray  # (K,) trace of T
    octo_vec: np.ndarray  # (K, 3) g = 1.5 (2 a + b), a_k = C_iik, b_i = C_ijj (see _winding_chunk)
    left: np.ndarray  # (K,) child node ids, -1 for leaves
    right: np.ndarray  # (K,)
    leaf_faces: np.ndarray  # (K, leaf_size) face ids of a leaf, -1 padding (all -1 for inner nodes)


def _build_winding_tree(tri: np.ndarray, leaf_size: int) -> _WindingTree:
    n_faces = len(tri)
    centroid = tri.mean(axis=1)
    area_normal = 0.5 * np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = np.linalg.norm(area_normal, axis=1)
    perm = np.arange(n_faces)
    ranges: list[tuple[int, int]] = []
    left: list[int] = []
    right: list[int] = []
    stack = [(0, n_faces, -1, 0)]  # (start, end, parent, 0 left / 1 right)
    while stack:
        s, e, parent, side = stack.pop()
        node = len(ranges)
        ranges.append((s, e))
        left.append(-1)
        right.append(-1)
        if parent >= 0:
            (left if side == 0 else right)[parent] = node
        if e - s <= leaf_size:
            continue
        idx = perm[s:e]
        c = centroid[idx]
        axis = int(np.argmax(c.max(axis=0) - c.min(axis=0)))
        half = (e - s) // 2
        perm[s:e] = idx[np.argpartition(c[:, axis], half)]
        stack.append((s + half, e, node, 1))
        stack.append((s, s + half, node, 0))
    n_nodes = len(ranges)
    center = np.empty((n_nodes, 3))
    radius = np.empty(n_nodes)
    dipole = np.empty((n_nodes, 3))
    quad = np.empty((n_nodes, 3, 3))
    octo = np.empty((n_nodes, 3, 3, 3))
    leaf_faces = np.full((n_nodes, leaf_size), -1, dtype=np.int64)
    for k, (s, e) in enumerate(ranges):
        idx = perm[s:e]
        w = area[idx]
        total = w.sum()
        c = (centroid[idx] * w[:, None]).sum(0) / total if total > 0 else centroid[idx].mean(0)
        center[k] = c
        radius[k] = np.sqrt(((tri[idx] - c) ** 2).sum(-1).max())
        dipole[k] = area_normal[idx].sum(0)
        # Exact moments over each triangle: the mean of y - c is the centroid offset; the mean of its
        # outer product is (sum_a w_a w_a^T + (sum_a w_a)(sum_a w_a)^T) / 12 for corners w_a.
        w_rel = tri[idx] - c
        quad[k] = area_normal[idx].T @ (centroid[idx] - c)
        s_w = w_rel.sum(axis=1)
        second = (np.einsum("fai,faj->fij", w_rel, w_rel) + np.einsum("fi,fj->fij", s_w, s_w)) / 12.0
        octo[k] = np.einsum("fi,fjk->ijk", area_normal[idx], second)
        if left[k] < 0:
            leaf_faces[k, : e - s] = idx
    a = np.einsum("niik->nk", octo)
    b = np.einsum("nijj->ni", octo)
    return _WindingTree(
        tri=tri,
        center=center,
        radius=radius,
        dipole=dipole,
        quad=quad.reshape(n_nodes, 9),
        octo=octo.reshape(n_nodes, 27),
        quad_trace=np.trace(quad, axis1=1, axis2=2),
        octo_vec=1.5 * (2.0 * a + b),
        left=np.array(left),
        right=np.array(right),
        leaf_faces=leaf_faces,
    )


def _solid_angles(tri: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Signed solid angle of triangles (M, 3, 3) seen from points (M, 3), Van Oosterom-Strackee."""
    a = tri[:, 0] - points
    b = tri[:, 1] - points
    c = tri[:, 2] - points
    la, lb, lc = (np.sqrt(np.einsum("ij,ij->i", x, x)) for x in (a, b, c))
    det = np.einsum("ij,ij->i", a, np.cross(b, c))
    denom = (
        la * lb * lc
        + np.einsum("ij,ij->i", a, b) * lc
        + np.einsum("ij,ij->i", b, c) * la
        + np.einsum("ij,ij->i", c, a) * lb
    )
    return 2.0 * np.arctan2(det, denom)


def winding_number(
    vertices: np.ndarray,
    faces: np.ndarray,
    points: np.ndarray,
    *,
    beta: float = 1.5,
    leaf_size: int = 8,
    point_chunk: int = 8192,
    pair_chunk: int = 1 << 20,
) -> np.ndarray:
    """Generalised winding number of a triangle mesh at points (P, 3) -> (P,).

    1 inside and 0 outside a closed outward-wound mesh (-1 inside an inward-wound one); degrades
    gracefully on small holes and self-intersections. Triangle clusters whose bounding ball is farther
    than ``beta`` x its radius are evaluated by a second-order expansion, the rest exactly. Measured
    largest error against brute force (sphere, torus, the figure; points uniform or near the surface):
    0.03 at beta 1.5, 0.006 at beta 2; ``beta=inf`` is exact brute force (~50x slower). Memory is
    bounded by ``point_chunk`` and ``pair_chunk``.
    """
    tri = _triangles(vertices, faces)
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points: expected (P, 3), got {pts.shape}")
    out = np.zeros(len(pts))
    if len(tri) == 0 or len(pts) == 0:
        return out
    tree = _build_winding_tree(tri, leaf_size)
    for s in range(0, len(pts), point_chunk):
        out[s : s + point_chunk] = _winding_chunk(tree, pts[s : s + point_chunk], beta, pair_chunk)
    return out / (4.0 * np.pi)


def _winding_chunk(tree: _WindingTree, pts: np.ndarray, beta: float, pair_chunk: int) -> np.ndarray:
    n = len(pts)
    omega = np.zeros(n)
    pi = np.arange(n)
    ni = np.zeros(n, dtype=np.int64)
    exact_p: list[np.ndarray] = []
    exact_f: list[np.ndarray] = []
    while pi.size:
        d = tree.center[ni] - pts[pi]
        dist = np.sqrt(np.einsum("ij,ij->i", d, d))
        far = dist > beta * tree.radius[ni]
        if far.any():
            # Solid angle of a patch: the integral of n . K(y - p) dA with K(r) = r / |r|^3, K expanded
            # to second order about the center (Barill et al. 2018): N . K(d) + T : dK + C : d2K / 2,
            # dK_ij = I_ij / |d|^3 - 3 d_i d_j / |d|^5 and
            # d2K_ijk = -3 (I_ij d_k + I_ik d_j + I_jk d_i) / |d|^5 + 15 d_i d_j d_k / |d|^7.
            df, r, nf = d[far], dist[far], ni[far]
            m = len(df)
            dd = (df[:, :, None] * df[:, None, :]).reshape(m, 9)
            ddd = (dd[:, :, None] * df[:, None, :]).reshape(m, 27)
            inv2 = 1.0 / (r * r)
            inv3 = inv2 / r
            # With the contractions folded at build time the series is a few dot products:
            # (d . N + tr T - 3 d^T T d / |d|^2 - d . g / |d|^2 + 7.5 C(d, d, d) / |d|^4) / |d|^3.
            val = inv3 * (
                np.einsum("ij,ij->i", df, tree.dipole[nf])
                + tree.quad_trace[nf]
                - inv2
                * (
                    3.0 * np.einsum("ij,ij->i", dd, tree.quad[nf])
                    + np.einsum("ij,ij->i", df, tree.octo_vec[nf])
                )
                + 7.5 * inv2 * inv2 * np.einsum("ij,ij->i", ddd, tree.octo[nf])
            )
            omega += np.bincount(pi[far], weights=val, minlength=n)
        pi, ni = pi[~far], ni[~far]
        leaf = tree.left[ni] < 0
        lf = tree.leaf_faces[ni[leaf]]
        valid = lf >= 0
        exact_p.append(np.broadcast_to(pi[leaf, None], lf.shape)[valid])
        exact_f.append(lf[valid])
        inner_p, inner_n = pi[~leaf], ni[~leaf]
        pi = np.concatenate([inner_p, inner_p])
        ni = np.concatenate([tree.left[inner_n], tree.right[inner_n]])
    ep = np.concatenate(exact_p)
    ef = np.concatenate(exact_f)
    for s in range(0, len(ep), pair_chunk):
        p, f = ep[s : s + pair_chunk], ef[s : s + pair_chunk]
        omega += np.bincount(p, weights=_solid_angles(tree.tri[f], pts[p]), minlength=n)
    return omega


def inside_mesh(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, **kwargs) -> np.ndarray:
    """Inside test for (nearly) watertight meshes: winding number > 0.5 -> bool (P,).

    Orientation-aware: an inward-wound mesh reports nothing inside. kwargs go to ``winding_number``.
    """
    return winding_number(vertices, faces, points, **kwargs) > 0.5


# ---------------------------------------------------------------------------------------------------
# One prediction against its ground truth, and tables


@dataclass(frozen=True)
class MeshScores:
    """Scores of one predicted mesh against its ground truth (OccNet conventions)."""

    chamfer_l1: float  # 0.5 (accuracy + completeness), unsquared, unit-cube units
    chamfer_l1_x10: float  # 10 x chamfer_l1: the scale of the paper's Table 1
    normal_consistency: float  # in [0, 1], 1 best
    iou: float  # volumetric IoU on the occupancy points, in [0, 1]
    failed: bool  # True: the prediction was empty or invalid and got the worst-case scores
    reason: str = ""  # why it failed (empty when it did not)

    @classmethod
    def worst(cls, reason: str, padding: float = DEFAULT_PADDING) -> MeshScores:
        """Worst-case scores for a missing/invalid prediction: Chamfer at the padded-cube diagonal
        (no real prediction inside the cube can be farther), normal consistency 0 and IoU 0."""
        cd = worst_chamfer_l1(padding)
        return cls(cd, 10 * cd, 0.0, 0.0, True, reason)


def _prediction_problem(vertices, faces) -> str | None:
    if vertices is None or faces is None:
        return "no mesh"
    v = np.asarray(vertices)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[-1] != 3 or len(v) == 0:
        return f"no vertices (shape {v.shape})"
    if f.ndim != 2 or f.shape[-1] != 3 or len(f) == 0:
        return f"no faces (shape {f.shape})"
    if not np.issubdtype(f.dtype, np.integer) or f.min() < 0 or f.max() >= len(v):
        return "face indices invalid or out of range"
    if not np.isfinite(v.astype(np.float64)).all():
        return "non-finite vertex coordinates"
    return None


def evaluate_mesh(
    pred_vertices: np.ndarray | None,
    pred_faces: np.ndarray | None,
    gt_points: np.ndarray,
    gt_normals: np.ndarray,
    occ_points: np.ndarray,
    occ_gt: np.ndarray,
    n_points: int = 100_000,
    seed: int = 0,
    padding: float = DEFAULT_PADDING,
) -> MeshScores:
    """Score a predicted mesh (V, 3)/(F, 3) against ground truth surface samples (M, 3) with normals
    (M, 3) and occupancy labels occ_gt (Q,) at occ_points (Q, 3).

    ``n_points`` are sampled on the prediction (seeded). A None, empty, non-finite or zero-area
    prediction gets ``MeshScores.worst`` with the reason; distances are capped at the same worst-case
    value so that a prediction never scores worse than no prediction. Ground truth problems raise.
    """
    gt_points = _check_points(gt_points, "gt_points")
    occ_points = _check_points(occ_points, "occ_points")
    occ_gt = np.asarray(occ_gt, dtype=bool)
    if occ_gt.shape != (len(occ_points),):
        raise ValueError(f"occ_gt shape {occ_gt.shape} does not match occ_points {occ_points.shape}")
    problem = _prediction_problem(pred_vertices, pred_faces)
    if problem is not None:
        return MeshScores.worst(problem, padding)
    try:
        pts, nrm = sample_surface(pred_vertices, pred_faces, n_points, seed, source="prediction")
    except InvalidMeshError as exc:
        return MeshScores.worst(exc.reason, padding)
    pm = point_metrics(pts, nrm, gt_points, gt_normals)
    cd = min(pm["chamfer_l1"], worst_chamfer_l1(padding))
    nc = pm["normal_consistency"]
    iou = volumetric_iou(inside_mesh(pred_vertices, pred_faces, occ_points), occ_gt)
    return MeshScores(cd, 10 * cd, nc, iou, False)


_SCORE_FIELDS = ("chamfer_l1", "chamfer_l1_x10", "normal_consistency", "iou")


def summarise(scores: Sequence[MeshScores]) -> dict[str, float]:
    """Means over shapes (failed ones included at their worst-case scores), plus n and n_failed."""
    if len(scores) == 0:
        return {"n": 0, "n_failed": 0, **{k: float("nan") for k in _SCORE_FIELDS}}
    rows = [asdict(s) for s in scores]
    out: dict[str, float] = {"n": len(rows), "n_failed": sum(bool(r["failed"]) for r in rows)}
    for k in _SCORE_FIELDS:
        out[k] = float(np.mean([r[k] for r in rows]))
    return out


DEFAULT_COLUMNS = {
    "chamfer_l1_x10": "Chamfer-L1 x10 (paper scale)",
    "chamfer_l1": "Chamfer-L1",
    "iou": "IoU",
    "normal_consistency": "Normal consistency",
    "n": "shapes",
    "n_failed": "failed",
}


def markdown_table(
    rows: Mapping[str, Mapping[str, float]],
    columns: Mapping[str, str] | None = None,
    digits: int = 4,
    first_header: str = "Method",
) -> str:
    """A Markdown table, one row per method: ``rows`` maps a method name to its ``summarise`` dict
    (or any dict of numbers; a missing value prints as a dash). ``columns`` maps keys to headers."""
    columns = dict(DEFAULT_COLUMNS if columns is None else columns)
    lines = [
        "| " + " | ".join([first_header, *columns.values()]) + " |",
        "|" + "|".join(["---"] + ["---:"] * len(columns)) + "|",
    ]
    for name, values in rows.items():
        cells = [str(name)]
        for key in columns:
            v = values.get(key)
            if v is None:
                cells.append("-")
            elif isinstance(v, int | np.integer) and not isinstance(v, bool):
                cells.append(str(int(v)))
            else:
                cells.append(f"{float(v):.{digits}f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
