"""Dense correspondence in the canonical (hub) space, semantic label transfer and the Semantic Matching Score.

See docs/MODEL.md, "Using the space". Every shape i is deformed to the hub, giving canonical coordinates
Phi_i0(X_i) (an (N, 3) array per shape; this module never sees the deformer). Then

- psi_ij(x) = argmin_{y in X_j} ||Phi_i0(x) - Phi_j0(y)||: nearest neighbours in canonical space, by a
  KD-tree (scipy cKDTree), queried in chunks; never a dense all-pairs matrix (100k x 100k would be 40 GB).
- Labels travel along psi: L_i(x) := L_j(psi_ij(x)).
- S(X_i, X_j) = 1/2 (mean_{x in X_i} [L(x) == L(psi_ij(x))] + mean_{x in X_j} [L(x) == L(psi_ji(x))]),
  and its baseline: the same matching in the original (normalised) space.
- Templates: shapes nearest the hub (smallest latent norm), and latent-space nearest neighbours.

Label convention: integer part labels >= 0; ``UNLABELLED`` (-1) marks a point without a label.
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Mapping, Sequence
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from pipeline.errors import InvalidMeshError

UNLABELLED = -1

# cKDTree queries use every core the process may use (docs/STACK.md: 100k x 100k in ~0.2 s on 2 cores).
DEFAULT_WORKERS = -1

# Query points per cKDTree call: bounds the temporary (index, distance) buffers of one call to ~1.5 MB
# while keeping the per-call overhead negligible.
DEFAULT_CHUNK = 65_536

# The paper's SMS on ShapeNet chairs, 10,000 random pairs (for README tables).
PAPER_SMS = {"baseline": 0.779, "canonical": 0.816}


def _points(points: np.ndarray, name: str) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name}: expected an (N, 3) array, got shape {p.shape}")
    if len(p) == 0:
        raise InvalidMeshError(name, "no points")
    if not np.isfinite(p).all():
        raise InvalidMeshError(name, "non-finite coordinates (did the deformation diverge?)")
    return p


def build_tree(points: np.ndarray, name: str = "points") -> cKDTree:
    """A KD-tree over points (M, 3) for repeated ``nearest_correspondence`` queries into the same set.

    ``name`` (a shape id) goes into the error raised for an empty or non-finite set.
    """
    # balanced_tree=False builds 2-4x faster on clustered surface samples and queries as fast.
    return cKDTree(_points(points, name), balanced_tree=False)


def nearest_correspondence(
    canonical_src: np.ndarray,
    canonical_dst: np.ndarray | None = None,
    tree: cKDTree | None = None,
    workers: int = DEFAULT_WORKERS,
    chunk: int = DEFAULT_CHUNK,
    name: str = "src->dst",
) -> tuple[np.ndarray, np.ndarray]:
    """psi_ij by nearest neighbours in canonical space.

    canonical_src (N, 3), canonical_dst (M, 3) (or a prebuilt ``tree = build_tree(canonical_dst)``;
    both may be given, then they must agree in size) -> index (N,) int64 into dst and distance (N,)
    float32, the Euclidean distance of each match in canonical units. Ties go to one of the tied
    points, deterministically. ``name`` (e.g. "chair_12->chair_40") names the pair in errors.
    """
    src = _points(canonical_src, f"{name} (source)")
    if tree is None:
        if canonical_dst is None:
            raise ValueError(f"{name}: give canonical_dst or a prebuilt tree")
        tree = build_tree(canonical_dst, f"{name} (target)")
    elif canonical_dst is not None and len(canonical_dst) != tree.n:
        raise ValueError(f"{name}: tree holds {tree.n} points but canonical_dst has {len(canonical_dst)}")
    if tree.m != 3:
        raise ValueError(f"{name}: tree is over {tree.m}-d points, expected 3-d")
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    index = np.empty(len(src), dtype=np.int64)
    distance = np.empty(len(src), dtype=np.float32)
    for s in range(0, len(src), chunk):
        d, i = tree.query(src[s : s + chunk], k=1, workers=workers)
        index[s : s + chunk] = i
        distance[s : s + chunk] = d
    return index, distance


def transfer_labels(
    index: np.ndarray,
    dst_labels: np.ndarray,
    distance: np.ndarray | None = None,
    max_distance: float | None = None,
) -> np.ndarray:
    """Labels of the source points through a map: out[k] = dst_labels[index[k]] -> (N,) int64.

    With ``max_distance`` (canonical units; needs ``distance`` from ``nearest_correspondence``), a match
    farther than it is not trusted and gets ``UNLABELLED`` (-1): a source part with no counterpart on
    the target (an armrest on a chair without arms) then stays unlabelled instead of borrowing the
    label of whatever surface happens to be nearest. Unlabelled target points pass -1 through.
    """
    idx = np.asarray(index)
    labels = np.asarray(dst_labels)
    if idx.ndim != 1 or labels.ndim != 1:
        raise ValueError(f"expected 1-d index and labels, got shapes {idx.shape} and {labels.shape}")
    if not np.issubdtype(idx.dtype, np.integer):
        raise ValueError(f"index must be integer, got {idx.dtype}")
    if idx.size and (idx.min() < 0 or idx.max() >= len(labels)):
        raise ValueError(f"index out of range for {len(labels)} target labels")
    out = labels[idx].astype(np.int64)
    if max_distance is not None:
        if distance is None:
            raise ValueError("max_distance needs the match distances")
        dist = np.asarray(distance)
        if dist.shape != idx.shape:
            raise ValueError(f"distance shape {dist.shape} does not match index {idx.shape}")
        out[~(dist <= max_distance)] = UNLABELLED  # NaN distances are not trusted either
    return out


def _match_rate(labels_src: np.ndarray, transferred: np.ndarray) -> float:
    # Unlabelled source points have nothing to agree with: excluded. A labelled point matched onto an
    # unlabelled one counts as a miss (-1 never equals a label >= 0), so mapping into unlabelled
    # regions is not rewarded.
    keep = labels_src != UNLABELLED
    n = np.count_nonzero(keep)
    if n == 0:
        return math.nan
    return float(np.count_nonzero(labels_src[keep] == transferred[keep]) / n)


def _labels(labels: np.ndarray, n: int, name: str) -> np.ndarray:
    lab = np.asarray(labels)
    if lab.shape != (n,):
        raise ValueError(f"{name}: labels shape {lab.shape} does not match {n} points")
    if not np.issubdtype(lab.dtype, np.integer):
        raise ValueError(f"{name}: labels must be integers, got {lab.dtype}")
    return lab.astype(np.int64, copy=False)


def semantic_matching_terms(
    labels_i: np.ndarray,
    canon_i: np.ndarray,
    labels_j: np.ndarray,
    canon_j: np.ndarray,
    tree_i: cKDTree | None = None,
    tree_j: cKDTree | None = None,
    workers: int = DEFAULT_WORKERS,
    name: str = "i<->j",
) -> tuple[float, float]:
    """The two halves of the SMS: (mean over X_i of [L(x) == L(psi_ij(x))], same over X_j with psi_ji).

    Points labelled -1 are left out of their half's mean (a half with no labelled point is NaN).
    Prebuilt trees over canon_i / canon_j save rebuilding them when a shape appears in many pairs.
    """
    li = _labels(labels_i, len(canon_i), f"{name} (i)")
    lj = _labels(labels_j, len(canon_j), f"{name} (j)")
    idx_ij, _ = nearest_correspondence(
        canon_i, None if tree_j is not None else canon_j, tree_j, workers, name=f"{name} (i->j)"
    )
    idx_ji, _ = nearest_correspondence(
        canon_j, None if tree_i is not None else canon_i, tree_i, workers, name=f"{name} (j->i)"
    )
    return _match_rate(li, lj[idx_ij]), _match_rate(lj, li[idx_ji])


def semantic_matching_score(
    labels_i: np.ndarray, canon_i: np.ndarray, labels_j: np.ndarray, canon_j: np.ndarray, **options: Any
) -> float:
    """Semantic Matching Score S(X_i, X_j) in [0, 1] (docs/MODEL.md), matching in the space of the coordinates
    given: canonical coordinates for ShapeFlow, original normalised ones for the baseline.

    labels_i (N,) int, canon_i (N, 3), labels_j (M,), canon_j (M, 3). Unlabelled points (-1) are
    excluded from the means; a labelled point whose match is unlabelled counts as a mismatch. Raises
    ValueError when either shape has no labelled point at all (the score would be undefined).
    """
    s_ij, s_ji = semantic_matching_terms(labels_i, canon_i, labels_j, canon_j, **options)
    if math.isnan(s_ij) or math.isnan(s_ji):
        name = options.get("name", "i<->j")
        raise ValueError(f"{name}: a shape without any labelled point has no semantic matching score")
    return 0.5 * (s_ij + s_ji)


# ---------------------------------------------------------------------------------------------------
# SMS over random pairs of a catalog


def _pair_from_linear(k: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Map k in [0, n(n-1)/2) to the k-th pair (i, j), i < j, in row-major order of the upper triangle."""
    k = np.asarray(k, dtype=np.int64)
    # Row i starts at s(i) = i (2n - i - 1) / 2; invert the quadratic in float, then fix rounding.
    b = 2 * n - 1
    i = np.floor((b - np.sqrt(np.maximum(b * b - 8.0 * k, 0.0))) / 2).astype(np.int64)

    def start(r: np.ndarray) -> np.ndarray:
        return r * (2 * n - r - 1) // 2

    i = np.where(start(i) > k, i - 1, i)
    i = np.where(start(i + 1) <= k, i + 1, i)
    j = k - start(i) + i + 1
    return i, j


def random_pairs(n_items: int, n_pairs: int, seed: int) -> np.ndarray:
    """``min(n_pairs, n(n-1)/2)`` distinct unordered pairs (i, j), i < j, of range(n_items) -> (P, 2) int64,
    uniform without replacement, deterministic for a seed, in sampling order."""
    total = n_items * (n_items - 1) // 2
    n = min(int(n_pairs), total)
    if n <= 0:
        return np.zeros((0, 2), dtype=np.int64)
    # Generator.choice without replacement samples a few of a huge population without materialising it.
    k = np.random.default_rng(seed).choice(total, size=n, replace=False)
    i, j = _pair_from_linear(k, n_items)
    return np.stack([i, j], axis=1)


def _summary(values: Sequence[float]) -> dict[str, float]:
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return {"mean": math.nan, "std": math.nan, "n": 0}
    return {"mean": float(v.mean()), "std": float(v.std()), "n": int(v.size)}


def sms_table(
    shape_points: Mapping[Hashable, tuple[np.ndarray, np.ndarray, np.ndarray]],
    n_pairs: int,
    seed: int = 0,
    workers: int = DEFAULT_WORKERS,
    n_points: int | None = None,
) -> dict[str, Any]:
    """SMS of ShapeFlow (matching in canonical space) against the baseline (matching in the original
    normalised space) on random distinct pairs of labelled shapes.

    shape_points maps a shape id to (points_original (N, 3), points_canonical (N, 3), labels (N,)).
    Shapes without any labelled point are skipped (listed under "skipped"). Pairs are drawn uniformly
    without replacement (all of them when fewer than ``n_pairs`` exist), ids sorted first so the draw
    does not depend on dict order. Returns {"canonical": {mean, std, n}, "baseline": {mean, std, n},
    "pairs": [{"i", "j", "canonical", "baseline"}, ...], "n_pairs_requested", "seed", "skipped"}, all
    plain JSON types (ids as given). std is the population standard deviation over pairs.

    ``n_points`` scores each shape on a fixed random subset of that many points (the same subset in
    both spaces, drawn from ``seed``): the cost is ~4 KD-tree queries of the shape size per pair
    (100k points: ~0.9 s per pair on 2 cores), so thousands of pairs want a few thousand points.
    """
    labelled, skipped = [], []
    points: dict[Hashable, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    rng = np.random.default_rng(seed)
    for sid in sorted(shape_points, key=str):
        orig, canon, labels = shape_points[sid]
        lab = _labels(labels, len(orig), str(sid))
        if len(canon) != len(orig):
            raise ValueError(f"{sid}: {len(orig)} original points but {len(canon)} canonical ones")
        if n_points is not None and len(orig) > n_points:
            keep = np.sort(rng.choice(len(orig), size=n_points, replace=False))
            orig, canon, lab = np.asarray(orig)[keep], np.asarray(canon)[keep], lab[keep]
        points[sid] = (orig, canon, lab)
        (labelled if np.any(lab != UNLABELLED) else skipped).append(sid)
    pairs = random_pairs(len(labelled), n_pairs, seed)
    trees: dict[tuple[Hashable, str], cKDTree] = {}

    def tree(sid: Hashable, space: str) -> cKDTree:
        # Each shape's trees are built once however many pairs it is in.
        if (sid, space) not in trees:
            pts = points[sid][0 if space == "original" else 1]
            trees[sid, space] = build_tree(pts, f"{sid} ({space})")
        return trees[sid, space]

    rows = []
    for a, b in pairs:
        si, sj = labelled[a], labelled[b]
        row = {"i": _plain(si), "j": _plain(sj)}
        # ShapeFlow matches in canonical space (column 1 of the points), the baseline in the original one (0).
        for column, space, key in ((1, "canonical", "canonical"), (0, "original", "baseline")):
            trees_ij = {"tree_i": tree(si, space), "tree_j": tree(sj, space)}
            pi, pj = points[si][column], points[sj][column]
            li, lj = points[si][2], points[sj][2]
            row[key] = semantic_matching_score(li, pi, lj, pj, **trees_ij, workers=workers, name=f"{si}<->{sj}")
        rows.append(row)
    return {
        "canonical": _summary([r["canonical"] for r in rows]),
        "baseline": _summary([r["baseline"] for r in rows]),
        "pairs": rows,
        "n_pairs_requested": int(n_pairs),
        "seed": int(seed),
        "skipped": [_plain(s) for s in skipped],
    }


def _plain(x: Any) -> Any:
    return x.item() if isinstance(x, np.generic) else x


def sms_markdown(table: Mapping[str, Any], digits: int = 3, paper: bool = True) -> str:
    """A Markdown table of an ``sms_table`` result: one row per method (mean +- std over n pairs),
    with the paper's ShapeNet-chairs figures in a last column when ``paper``."""
    header = ["Method", "SMS (mean)", "std", "pairs"] + (["paper (ShapeNet chairs)"] if paper else [])
    lines = ["| " + " | ".join(header) + " |", "|---|" + "---:|" * (len(header) - 1)]
    for key, label in (
        ("baseline", "Nearest neighbour, original space"),
        ("canonical", "ShapeFlow, canonical space"),
    ):
        s = table[key]
        cells = [label, f"{s['mean']:.{digits}f}", f"{s['std']:.{digits}f}", str(int(s["n"]))]
        if paper:
            cells.append(f"{PAPER_SMS[key]:.3f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------------
# Templates and latent-space retrieval
