"""Dense correspondence error against ground truth (shapes with known vertex-to-vertex correspondence).

Where the shapes of a catalog share one connectivity (registrations, posed characters), vertex v of shape A
corresponds to vertex v of shape B. A map psi sends each vertex of A to a vertex of B; its error at v is the
distance from the matched vertex to the true one, as a fraction of B's bounding-box diagonal:

    e(v) = | B[psi(v)] - B[v] | / diag(B)

reported as the mean and the share of vertices within 2%, 5% and 10% (and as a cumulative curve, the
Princeton correspondence benchmark's convention, with Euclidean instead of geodesic distance). Two maps are
compared: nearest neighbours in the canonical (hub) space, and nearest neighbours in the original
(normalised) space, the baseline. The error is invariant to a similarity transform of B: B's normalised
frame gives the same fractions as its source coordinates.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np
from scipy.spatial import cKDTree

#: Error thresholds (fractions of the target's bounding-box diagonal) of the summary.
THRESHOLDS: tuple[float, ...] = (0.02, 0.05, 0.1)


def bbox_diagonal(vertices: np.ndarray) -> float:
    v = np.asarray(vertices, dtype=np.float64)
    return float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))


def map_errors(target: np.ndarray, matched: np.ndarray) -> np.ndarray:
    """Errors of a map onto `target` (V, 3) with shared connectivity: matched[v] is the index into target
    that vertex v was sent to; the true one is v. Returns (V,) fractions of the target's diagonal."""
    t = np.asarray(target, dtype=np.float64)
    m = np.asarray(matched, dtype=np.int64)
    if m.shape != (len(t),):
        raise ValueError(f"a map of {len(t)} vertices needs {len(t)} matches, got shape {m.shape}")
    if len(t) and (m.min() < 0 or m.max() >= len(t)):
        raise ValueError("matches must index the target's vertices")
    diag = bbox_diagonal(t)
    if not diag > 0:
        raise ValueError("the target's vertices all coincide")
    return np.linalg.norm(t[m] - t, axis=1) / diag


def nearest_map(source: np.ndarray, target: np.ndarray, workers: int = 1) -> np.ndarray:
    """Index of the nearest target point for every source point: (N, 3), (M, 3) -> (N,)."""
    return cKDTree(np.asarray(target, dtype=np.float64)).query(np.asarray(source, np.float64), workers=workers)[1]


def summarise(errors: Iterable[np.ndarray] | np.ndarray, thresholds: Sequence[float] = THRESHOLDS) -> dict:
    """{"mean_error", "within": {"0.02": share, ...}, "n"} over all vertices of all given maps."""
    if isinstance(errors, np.ndarray):
        e = errors.astype(np.float64).ravel()
    else:
        parts = [np.asarray(x, np.float64).ravel() for x in errors]
        e = np.concatenate(parts) if parts else np.zeros(0)
    if e.size == 0:
        return {"mean_error": float("nan"), "within": {str(t): float("nan") for t in thresholds}, "n": 0}
    return {
        "mean_error": float(e.mean()),
        "within": {str(t): float((e <= t).mean()) for t in thresholds},
        "n": int(e.size),
    }


def cumulative_curve(errors: np.ndarray, max_error: float = 0.25, n: int = 51) -> dict[str, list[float]]:
    """Share of vertices within each error threshold in [0, max_error]: {"threshold": [...], "share": [...]}."""
    e = np.sort(np.asarray(errors, dtype=np.float64).ravel())
    t = np.linspace(0.0, max_error, n)
    share = np.searchsorted(e, t, side="right") / max(1, e.size)
    return {"threshold": [float(x) for x in t], "share": [float(x) for x in share]}


def pair_errors(
    original_a: np.ndarray,
    original_b: np.ndarray,
    canonical_a: np.ndarray,
    canonical_b: np.ndarray,
    workers: int = 1,
) -> tuple[np.ndarray, np.ndarray]:
    """(canonical-space map errors, original-space map errors) of A's vertices mapped onto B's, for two
    shapes with shared connectivity (all four arrays (V, 3), vertex v of A corresponding to v of B)."""
    if not (len(original_a) == len(original_b) == len(canonical_a) == len(canonical_b)):
        raise ValueError("shapes with shared connectivity must have the same number of vertices")
    canon = map_errors(original_b, nearest_map(canonical_a, canonical_b, workers))
    base = map_errors(original_b, nearest_map(original_a, original_b, workers))
    return canon, base


def error_record(canonical: Sequence[np.ndarray], original: Sequence[np.ndarray], n_pairs: int) -> dict:
    """The correspondence error file (layout `correspondence_error`): for the canonical-space map and the
    original-space nearest neighbour, {"mean_error", "within", "n" (vertices), "pairs", "curve"}."""
    out = {}
    for name, errors in (("canonical", canonical), ("original", original)):
        e = np.concatenate([np.asarray(x, np.float64).ravel() for x in errors]) if errors else np.zeros(0)
        out[name] = {**summarise(e), "pairs": int(n_pairs), "curve": cumulative_curve(e)}
    return out
