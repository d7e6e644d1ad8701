"""Reconstruction metrics with the conventions of Occupancy Networks (the paper's Table 1).

Every function here is pure numpy (plus scipy's cKDTree) and works in the normalised frame of the
shapes: the unit cube [-0.5, 0.5]^3, occupancy points uniform in the cube padded by ``padding`` on
each side (OccNet: 0.1). See docs/MODEL.md, "Metric conventions":

- Chamfer-L1 = 0.5 (accuracy + completeness), each a mean UNSQUARED nearest-neighbour distance
  (accuracy: predicted points to ground truth, completeness: ground truth to prediction). The paper's
  Table 1 prints 10 x this value; both are reported, the scaled one as ``chamfer_l1_x10``.
- Normal consistency = mean |n_pred . n_gt| over nearest neighbours, both ways, averaged.
- Volumetric IoU on occupancy points, inside/outside by the generalised winding number (the inside test
  and the surface sampler are ``pipeline.geometry``'s, the same that preprocessing uses).
- An empty or failed prediction gets explicit worst-case scores (``MeshScores.worst``), never dropped.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial import cKDTree

from pipeline.errors import InvalidMeshError
from pipeline.geometry import inside_mesh, sample_surface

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
        samples = sample_surface(pred_vertices, pred_faces, n_points, seed, source="prediction")
    except InvalidMeshError as exc:
        return MeshScores.worst(exc.reason, padding)
    pm = point_metrics(samples.points, samples.normals, gt_points, gt_normals)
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
