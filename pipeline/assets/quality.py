"""Quality checks of a deformed asset: Chamfer to the target, volume, collapsed and flipped faces,
self-intersection (a uniform-grid broad phase, then Moller's (1997) triangle-triangle test, vectorised),
whether the surface is closed, the template's own state before deformation (closed, self-intersecting),
the map's smallest local squeeze, and the verdict the library index carries: clean or not, and why."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Mapping
from typing import Any, NamedTuple

import numpy as np

from pipeline.errors import InvalidMeshError
from pipeline.geometry import sample_surface
from pipeline.metrics import chamfer_l1, normal_consistency
from shapeflow_model import enclosed_volume

# An asset's QA row as the library's readers show it (the Prefect artifact, the report's table), in this order.
QA_COLUMNS = (
    "asset_id",
    "template",
    "target",
    "chamfer_l1",
    "volume_ratio",
    "degenerate_faces",
    "self_intersects",
    "clean",
    "closed",
    "template_self_intersects",
    "smallest_local_squeeze",
    "flaws",
    "full_clean",
)


def _orient2d(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    return (b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (c[..., 0] - a[..., 0])


def _snap(x: np.ndarray, eps: float | np.ndarray) -> np.ndarray:
    return np.where(np.abs(x) < eps, 0.0, x)


def _segments_meet_2d(p: np.ndarray, q: np.ndarray, r: np.ndarray, s: np.ndarray, eps2: float) -> np.ndarray:
    """Do 2-d segments pq and rs (P, 2 each) meet (touching included)?"""
    o1, o2 = _snap(_orient2d(p, q, r), eps2), _snap(_orient2d(p, q, s), eps2)
    o3, o4 = _snap(_orient2d(r, s, p), eps2), _snap(_orient2d(r, s, q), eps2)
    collinear = (o1 == 0) & (o2 == 0) & (o3 == 0) & (o4 == 0)
    # Collinear segments meet only if their extents overlap on both axes.
    box = np.all(
        np.maximum(np.minimum(p, q), np.minimum(r, s)) <= np.minimum(np.maximum(p, q), np.maximum(r, s)),
        axis=1,
    )
    return np.where(collinear, box, (o1 * o2 <= 0) & (o3 * o4 <= 0))


def _inside_2d(pt: np.ndarray, t: np.ndarray, eps2: float) -> np.ndarray:
    """Is the 2-d point pt (P, 2) in the triangle t (P, 3, 2) (boundary included)?"""
    o = np.stack([_snap(_orient2d(t[:, k], t[:, (k + 1) % 3], pt), eps2) for k in range(3)], axis=1)
    return np.all(o >= 0, axis=1) | np.all(o <= 0, axis=1)


def _coplanar_overlap(v2: np.ndarray, u2: np.ndarray, eps2: float) -> np.ndarray:
    """Do coplanar triangles overlap? v2, u2 (P, 3, 2): projected onto their common plane."""
    hit = np.zeros(len(v2), dtype=bool)
    for i in range(3):
        for j in range(3):
            hit |= _segments_meet_2d(v2[:, i], v2[:, (i + 1) % 3], u2[:, j], u2[:, (j + 1) % 3], eps2)
    # No edges cross: either one triangle lies inside the other, or they are apart.
    return hit | _inside_2d(v2[:, 0], u2, eps2) | _inside_2d(u2[:, 0], v2, eps2)


def _project_2d(points: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Drop the dominant axis of each normal (P, 3): points (P, K, 3) -> (P, K, 2), areas kept non-zero."""
    drop = np.argmax(np.abs(normal), axis=1)
    keep = np.stack([(drop + 1) % 3, (drop + 2) % 3], axis=1)
    return np.take_along_axis(points, keep[:, None, :], axis=2)


def _unit_normals(t: np.ndarray) -> np.ndarray:
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def segments_hit_triangles(p: np.ndarray, q: np.ndarray, tri: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """Does segment pq meet triangle tri? p, q (P, 3), tri (P, 3, 3) with non-zero area -> (P,) bool.

    Touching counts; ``eps`` (a length) is the tolerance for lying on the plane or on an edge.
    """
    n = _unit_normals(tri)
    dp = _snap(np.einsum("pd,pd->p", p - tri[:, 0], n), eps)
    dq = _snap(np.einsum("pd,pd->p", q - tri[:, 0], n), eps)
    in_plane = (dp == 0) & (dq == 0)
    crossing = (dp * dq <= 0) & ~in_plane
    out = np.zeros(len(p), dtype=bool)
    if crossing.any():
        c = np.flatnonzero(crossing)
        x = p[c] + (dp[c] / (dp[c] - dq[c]))[:, None] * (q[c] - p[c])
        t = tri[c]
        # Signed distance of x from each edge line, inwards positive: inside when none is below -eps.
        side = np.stack(
            [
                np.einsum("pd,pd->p", np.cross(t[:, (k + 1) % 3] - t[:, k], x - t[:, k]), n[c])
                / np.linalg.norm(t[:, (k + 1) % 3] - t[:, k], axis=1)
                for k in range(3)
            ],
            axis=1,
        )
        out[c] = np.all(side >= -eps, axis=1)
    if in_plane.any():
        c = np.flatnonzero(in_plane)
        t2 = _project_2d(tri[c], n[c])
        seg = _project_2d(np.stack([p[c], q[c]], axis=1), n[c])
        hit = _inside_2d(seg[:, 0], t2, eps * eps)
        for k in range(3):
            hit |= _segments_meet_2d(seg[:, 0], seg[:, 1], t2[:, k], t2[:, (k + 1) % 3], eps * eps)
        out[c] = hit
    return out


def _interval(p: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where a triangle crosses the other's plane, as an interval on the planes' common line.

    p (P, 3): vertices projected on the line, d (P, 3): their signed distances to the other plane
    (not all zero, not all of one strict sign).
    """
    d0, d1, d2 = d[:, 0], d[:, 1], d[:, 2]
    # The vertex alone on its side of the plane (Moller's case analysis).
    lone = np.where(
        d0 * d1 > 0,
        2,
        np.where(d0 * d2 > 0, 1, np.where((d1 * d2 > 0) | (d0 != 0), 0, np.where(d1 != 0, 1, 2))),
    )
    rows = np.arange(len(p))
    a, b = (lone + 1) % 3, (lone + 2) % 3
    pl, dl = p[rows, lone], d[rows, lone]
    with np.errstate(divide="ignore", invalid="ignore"):
        ta = pl + (p[rows, a] - pl) * dl / (dl - d[rows, a])
        tb = pl + (p[rows, b] - pl) * dl / (dl - d[rows, b])
    return np.minimum(ta, tb), np.maximum(ta, tb)


def triangles_intersect(tri_a: np.ndarray, tri_b: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """Exact-up-to-``eps`` triangle-triangle intersection (Moller 1997), vectorised over pairs.

    tri_a, tri_b (P, 3, 3) -> (P,) bool; touching counts as intersecting. ``eps`` is a length: vertices
    closer than it to the other triangle's plane count as on it. Triangles must have non-zero area.
    """
    V = np.asarray(tri_a, dtype=np.float64)
    U = np.asarray(tri_b, dtype=np.float64)
    n1, n2 = _unit_normals(V), _unit_normals(U)
    du = _snap(np.einsum("pkd,pd->pk", U - V[:, None, 0], n1), eps)
    dv = _snap(np.einsum("pkd,pd->pk", V - U[:, None, 0], n2), eps)
    apart = np.all(du > 0, 1) | np.all(du < 0, 1) | np.all(dv > 0, 1) | np.all(dv < 0, 1)
    coplanar = ~apart & (np.all(du == 0, 1) | np.all(dv == 0, 1))
    crossing = ~apart & ~coplanar
    out = np.zeros(len(V), dtype=bool)
    if crossing.any():
        c = np.flatnonzero(crossing)
        line = np.cross(n1[c], n2[c])
        # Projecting on the dominant axis of the line keeps the interval order and is cheaper.
        axis = np.argmax(np.abs(line), axis=1)
        pv = np.take_along_axis(V[c], axis[:, None, None], axis=2)[..., 0]
        pu = np.take_along_axis(U[c], axis[:, None, None], axis=2)[..., 0]
        lo_v, hi_v = _interval(pv, dv[c])
        lo_u, hi_u = _interval(pu, du[c])
        out[c] = np.maximum(lo_v, lo_u) <= np.minimum(hi_v, hi_u)
    if coplanar.any():
        c = np.flatnonzero(coplanar)
        out[c] = _coplanar_overlap(_project_2d(V[c], n1[c]), _project_2d(U[c], n1[c]), eps * eps)
    return out


def _adjacent_pairs_intersect(
    tri_a: np.ndarray, tri_b: np.ndarray, ids_a: np.ndarray, ids_b: np.ndarray, eps: float
) -> np.ndarray:
    """Do triangles that share one or two vertices (ids_a/ids_b (P, 3)) meet beyond what they share?

    One shared vertex s: T_a and T_b meet elsewhere iff the edge of one opposite s meets the other (their
    crossings of the planes' common line both start at s; the shorter one ends inside the other
    triangle). Two shared vertices: only a face folded flat onto its neighbour, i.e. coplanar with both
    free vertices on the same side of the shared edge. Three (duplicate faces) are not examined.
    """
    eq = ids_a[:, :, None] == ids_b[:, None, :]  # (P, 3 of a, 3 of b)
    n_shared = eq.sum(axis=(1, 2))
    out = np.zeros(len(tri_a), dtype=bool)
    rows = np.arange(len(tri_a))
    one = np.flatnonzero(n_shared == 1)
    if len(one):
        sa = np.argmax(eq[one].any(axis=2), axis=1)  # position of the shared vertex in a, and in b
        sb = np.argmax(eq[one].any(axis=1), axis=1)
        ta, tb = tri_a[one], tri_b[one]
        r = rows[: len(one)]
        out[one] = segments_hit_triangles(ta[r, (sa + 1) % 3], ta[r, (sa + 2) % 3], tb, eps) | (
            segments_hit_triangles(tb[r, (sb + 1) % 3], tb[r, (sb + 2) % 3], ta, eps)
        )
    two = np.flatnonzero(n_shared == 2)
    if len(two):
        fa = np.argmin(eq[two].any(axis=2), axis=1)  # the free vertex of a, and of b
        fb = np.argmin(eq[two].any(axis=1), axis=1)
        ta, tb = tri_a[two], tri_b[two]
        r = rows[: len(two)]
        c, d = ta[r, fa], tb[r, fb]
        p0, p1 = ta[r, (fa + 1) % 3], ta[r, (fa + 2) % 3]  # the shared edge
        n = _unit_normals(ta)
        flat = np.abs(np.einsum("pd,pd->p", d - p0, n)) < eps
        same_side = np.einsum("pd,pd->p", np.cross(p1 - p0, c - p0), np.cross(p1 - p0, d - p0)) > 0
        out[two] = flat & same_side
    return out


class _CellGrid(NamedTuple):
    """The broad phase's grid: each triangle's bounding box entered in every cell it overlaps, the entries
    sorted by cell."""

    ilo: np.ndarray  # (T, 3) the cell of each box's low corner
    dims: np.ndarray  # (3,) cells per axis
    key: np.ndarray  # (E,) each entry's cell (a flat index), sorted
    rep: np.ndarray  # (E,) each entry's triangle

    def cell(self, cells: np.ndarray) -> np.ndarray:
        """The flat index of (N, 3) cells."""
        return (cells[:, 0] * self.dims[1] + cells[:, 1]) * self.dims[2] + cells[:, 2]


def _cell_grid(lo: np.ndarray, hi: np.ndarray, origin: np.ndarray, diag: float) -> _CellGrid:
    """The boxes lo..hi (T, 3) in a grid of cells the median triangle extent wide, coarsened while a few
    huge triangles would enter too many cells."""
    h = max(float(np.median((hi - lo).max(axis=1))), diag * 1e-6)
    budget = 16 * len(lo) + 100_000
    while True:
        ilo = np.floor((lo - origin) / h).astype(np.int64)
        ihi = np.floor((hi - origin) / h).astype(np.int64)
        span = ihi - ilo + 1
        counts = span.prod(axis=1)
        if counts.sum() <= budget:
            break
        h *= 2.0
    total = int(counts.sum())
    rep = np.repeat(np.arange(len(lo)), counts)
    k = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    sx, sy = span[rep, 0], span[rep, 1]
    grid = _CellGrid(ilo, ihi.max(axis=0) + 1, np.empty(0, np.int64), rep)
    key = grid.cell(ilo[rep] + np.stack([k % sx, (k // sx) % sy, k // (sx * sy)], axis=1))
    order = np.argsort(key, kind="stable")
    return grid._replace(key=key[order], rep=rep[order])


def _candidate_pairs(
    grid: _CellGrid, lo: np.ndarray, hi: np.ndarray, pair_chunk: int
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Triangles (a, b) whose boxes overlap, at most about `pair_chunk` candidates at a time: pairs of
    entries in one cell, each pair only in the cell holding the low corner of its boxes' intersection (so
    no pair comes twice)."""
    total = len(grid.key)
    pos = np.arange(total)
    n_after = np.searchsorted(grid.key, grid.key, side="right") - pos - 1  # later entries in the same cell
    cum = np.cumsum(n_after)
    start = 0
    while start < total:
        # Take entries until their candidate pairs fill a chunk (at least one entry per chunk).
        base = cum[start - 1] if start else 0
        stop = max(int(np.searchsorted(cum, base + pair_chunk, side="right")), start + 1)
        cnt = n_after[start:stop]
        m = int(cnt.sum())
        if m:
            first = np.repeat(pos[start:stop], cnt)
            second = first + 1 + np.arange(m) - np.repeat(np.cumsum(cnt) - cnt, cnt)
            a, b = grid.rep[first], grid.rep[second]
            overlap = np.all((lo[a] <= hi[b]) & (lo[b] <= hi[a]), axis=1)
            owner = grid.cell(np.maximum(grid.ilo[a], grid.ilo[b])) == grid.key[first]
            sel = overlap & owner
            if sel.any():
                yield a[sel], b[sel]
        start = stop


def _pairs_intersect(tri: np.ndarray, fv: np.ndarray, a: np.ndarray, b: np.ndarray, eps: float) -> np.ndarray:
    """The narrow phase: whether triangles a[k] and b[k] meet other than along what they share."""
    shared = np.any(fv[a][:, :, None] == fv[b][:, None, :], axis=(1, 2))
    hit = np.zeros(len(a), dtype=bool)
    hit[~shared] = triangles_intersect(tri[a[~shared]], tri[b[~shared]], eps)
    hit[shared] = _adjacent_pairs_intersect(tri[a[shared]], tri[b[shared]], fv[a[shared]], fv[b[shared]], eps)
    return hit


def self_intersecting_pairs(
    vertices: np.ndarray,
    faces: np.ndarray,
    vertex_ids: np.ndarray | None = None,
    skip_faces: np.ndarray | None = None,
    tol: float = 1e-10,
    pair_chunk: int = 1 << 19,
    stop_at_first: bool = False,
) -> np.ndarray:
    """Pairs of faces (K, 2) int64 (i < j, sorted) that intersect other than along what they share.

    Faces with no common vertex: any contact (Moller's test). Faces sharing a vertex: contact away from
    it (a fold around the vertex). Faces sharing an edge: one folded flat onto the other.
    vertices (V, 3), faces (F, 3). ``vertex_ids`` (V,) says which vertices are the same point for
    adjacency (default: the vertex index; give welded ids for a mesh stored with split vertices).
    Faces in the boolean mask ``skip_faces`` (e.g. zero-area ones, which have no plane) are ignored.
    ``tol`` x the bounding-box diagonal is the plane-distance tolerance. Broad phase: each triangle's
    bounding box goes into the cells of a uniform grid it overlaps (cell = median triangle extent);
    candidate pairs share a cell, and a pair is examined only in the cell holding the low corner of its
    boxes' intersection, so no pair is tested twice. Memory is bounded by ``pair_chunk`` candidates.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    ids = np.arange(len(v)) if vertex_ids is None else np.asarray(vertex_ids)
    active = np.ones(len(f), dtype=bool) if skip_faces is None else ~np.asarray(skip_faces, dtype=bool)
    face_ids = np.flatnonzero(active)
    empty = np.zeros((0, 2), dtype=np.int64)
    if len(face_ids) < 2:
        return empty
    tri = v[f[face_ids]]
    fv = ids[f[face_ids]]
    lo, hi = tri.min(axis=1), tri.max(axis=1)
    origin = lo.min(axis=0)
    diag = float(np.linalg.norm(hi.max(axis=0) - origin))
    if not diag > 0:
        return empty
    found: list[np.ndarray] = []
    for a, b in _candidate_pairs(_cell_grid(lo, hi, origin, diag), lo, hi, pair_chunk):
        hit = _pairs_intersect(tri, fv, a, b, tol * diag)
        if hit.any():
            pa, pb = face_ids[a[hit]], face_ids[b[hit]]
            found.append(np.stack([np.minimum(pa, pb), np.maximum(pa, pb)], axis=1))
            if stop_at_first:
                break
    if not found:
        return empty
    pairs = np.concatenate(found)
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]


# ---------------------------------------------------------------------------------------------------
# Quality of one asset


def _face_geometry(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    cross = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    return area, cross


def _best_rotation(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The proper rotation R (3, 3) minimising sum ||R (src - mean) - (dst - mean)||^2 (Kabsch)."""
    a = src - src.mean(axis=0)
    b = dst - dst.mean(axis=0)
    u, _, wt = np.linalg.svd(a.T @ b)
    d = np.sign(np.linalg.det(wt.T @ u.T)) or 1.0
    return wt.T @ np.diag([1.0, 1.0, d]) @ u.T


def weld_ids(vertices: np.ndarray) -> np.ndarray:
    """Ids (V,) that are equal exactly for vertices at identical positions (for adjacency tests on
    meshes stored with split vertices)."""
    _, inverse = np.unique(np.asarray(vertices), axis=0, return_inverse=True)
    return inverse.reshape(-1)


def closed_surface(faces: np.ndarray, vertex_ids: np.ndarray | None = None) -> bool:
    """Whether triangles (F, 3) make a closed (watertight), consistently oriented surface: with vertices
    welded by ``vertex_ids`` (V,) (default: the vertex index), every directed edge occurs exactly once and
    its reverse exactly once (each edge shared by two faces that wind it opposite ways). A face that uses
    one welded vertex twice, a border, a non-manifold edge or a flipped face makes it open. Topology only:
    collapsed faces and self-intersections are checked apart (``asset_quality``)."""
    f = np.asarray(faces, dtype=np.int64)
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        return False
    ids = f if vertex_ids is None else np.asarray(vertex_ids, dtype=np.int64)[f]
    a, b = ids.reshape(-1), ids[:, [1, 2, 0]].reshape(-1)
    if np.any(a == b):
        return False
    n = int(ids.max()) + 1
    edges, counts = np.unique(a * n + b, return_counts=True)
    if np.any(counts != 1):
        return False
    reverse = np.sort((edges % n) * n + edges // n)
    return bool(np.array_equal(reverse, edges))


def template_state(
    rest_vertices: np.ndarray, faces: np.ndarray, area_eps: float = 1e-6, name: str = "template"
) -> dict[str, bool]:
    """The template's own state before any deformation: "template_closed" (``closed_surface`` with its
    vertices welded by position, and no face of area below ``area_eps`` x the mean face area) and
    "template_self_intersects" (``self_intersecting_pairs``, those faces skipped). Computed once per
    template; ``asset_quality`` takes it to tell the flaws the deformation made from the template's own."""
    r = np.asarray(rest_vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if r.ndim != 2 or r.shape[1] != 3 or not np.isfinite(r).all():
        raise InvalidMeshError(name, f"template vertices must be finite (V, 3), got {r.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0 or f.min() < 0 or f.max() >= len(r):
        raise InvalidMeshError(name, f"faces must be (F, 3) indices into {len(r)} vertices, got {f.shape}")
    area, _ = _face_geometry(r, f)
    flat = area < area_eps * area.mean()
    welded = weld_ids(r)
    pairs = self_intersecting_pairs(r, f, vertex_ids=welded, skip_faces=flat, stop_at_first=True)
    return {
        "template_closed": bool(closed_surface(f, welded) and not flat.any()),
        "template_self_intersects": bool(len(pairs)),
    }


def smallest_local_squeeze(move: Callable[[np.ndarray], np.ndarray], points: np.ndarray, h: float = 1e-4) -> float:
    """The smallest singular value of a map's Jacobian over ``points`` (N, 3): how far the map squeezes
    the most squeezed direction at any of them (1: nothing squeezed; 0.1: a region pressed to a tenth of
    its size). ``move`` maps (M, 3) points to (M, 3); it is called once, on the 6 N points offset by +-h
    along each axis (central differences, divided by the offsets as stored in float32)."""
    p = np.asarray(points, dtype=np.float32)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise ValueError(f"points: expected (N, 3) with N > 0, got {p.shape}")
    offsets = np.concatenate([np.eye(3, dtype=np.float32) * h, -np.eye(3, dtype=np.float32) * h])  # (6, 3)
    probes = (p[None] + offsets[:, None]).astype(np.float32)  # (6, N, 3)
    moved = np.asarray(move(probes.reshape(-1, 3)), dtype=np.float64).reshape(6, len(p), 3)
    step = probes[:3].astype(np.float64) - probes[3:].astype(np.float64)  # (3, N, 3): the actual 2h per axis
    jac = np.stack([(moved[k] - moved[k + 3]) / step[k, :, k : k + 1] for k in range(3)], axis=2)  # (N, 3, 3)
    return float(np.linalg.svd(jac, compute_uv=False)[:, -1].min())


def verdict(q: Mapping[str, Any]) -> tuple[bool, str]:
    """(clean, flaws) of an asset's quality figures (``asset_quality``'s keys): clean when it does not
    self-intersect and is closed wherever its template is closed; flaws names each defect and whose it is
    (the template's own or the deformation's), "" for none."""
    flaws = []
    if q["self_intersects"]:
        own = q["template_self_intersects"]
        flaws.append("self-intersects (so does its template)" if own else "self-intersects (the deformation)")
    if not q["closed"]:
        flaws.append("open (collapsed faces)" if q["template_closed"] else "open (its template is open)")
    clean = not q["self_intersects"] and (q["closed"] or not q["template_closed"])
    return clean, "; ".join(flaws)


def asset_quality(
    vertices: np.ndarray,
    faces: np.ndarray,
    rest_vertices: np.ndarray,
    target_points: np.ndarray,
    target_normals: np.ndarray | None = None,
    *,
    n_samples: int = 30_000,
    seed: int = 0,
    area_eps: float = 1e-6,
    template: Mapping[str, bool] | None = None,
    name: str = "asset",
) -> dict[str, Any]:
    """Quality of a deformed mesh (vertices (V, 3), faces (F, 3); rest_vertices (V, 3): the template
    before deformation) against its target's surface samples (M, 3) (and normals (M, 3)).

    Returns (plain Python types) ``surface_quality``'s figures and:
    - chamfer_l1: OccNet Chamfer-L1 (``pipeline.metrics.chamfer_l1``) of ``n_samples`` area-uniform
      samples of the deformed mesh (seeded) against target_points; normal_consistency when normals given.
    Raises InvalidMeshError naming ``name`` for non-finite or mismatched input.
    """
    v, f, r = _checked(vertices, faces, rest_vertices, name)
    samples = sample_surface(v, f, n_samples, seed, source=name)
    out: dict[str, Any] = {"chamfer_l1": chamfer_l1(samples.points, target_points)["chamfer_l1"]}
    if target_normals is not None:
        out["normal_consistency"] = normal_consistency(samples.points, samples.normals, target_points, target_normals)
    out.update(surface_quality(v, f, r, area_eps=area_eps, template=template, name=name))
    return out


def _checked(vertices: np.ndarray, faces: np.ndarray, rest_vertices: np.ndarray, name: str) -> tuple[np.ndarray, ...]:
    v = np.asarray(vertices, dtype=np.float64)
    r = np.asarray(rest_vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or r.shape != v.shape:
        raise InvalidMeshError(name, f"deformed vertices {v.shape} and rest vertices {r.shape} must be (V, 3)")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0 or f.min() < 0 or f.max() >= len(v):
        raise InvalidMeshError(name, f"faces must be (F, 3) indices into {len(v)} vertices, got {f.shape}")
    if not (np.isfinite(v).all() and np.isfinite(r).all()):
        raise InvalidMeshError(name, "non-finite vertex coordinates (did the deformation diverge?)")
    return v, f, r


def surface_quality(
    vertices: np.ndarray,
    faces: np.ndarray,
    rest_vertices: np.ndarray,
    *,
    area_eps: float = 1e-6,
    template: Mapping[str, bool] | None = None,
    name: str = "asset",
) -> dict[str, Any]:
    """The figures of a deformed mesh (vertices (V, 3), faces (F, 3); rest_vertices (V, 3): the template
    before deformation) that need no target (plain Python types):

    - volume, rest_volume, volume_ratio: signed enclosed volumes (divergence theorem) and deformed/rest
      (NaN when the rest volume is ~0, i.e. an open or flat template).
    - collapsed_faces: faces whose area fell below ``area_eps`` x the mean rest face area;
      flipped_faces: faces (not collapsed) whose normal points against the rest normal after removing
      the best global rotation (a fold, not a rigid motion); degenerate_faces: faces either collapsed
      or flipped (a face can be both only in the count of collapsed ones: collapsed faces have no normal).
    - self_intersecting_pairs, self_intersects: pairs of intersecting triangles sharing no vertex
      (adjacency from welded REST positions; collapsed faces skipped).
    - closed: the deformed surface is watertight: ``closed_surface`` (vertices welded at their rest
      positions) and no collapsed face.
    - template_closed, template_self_intersects: the template before deformation (``template_state``;
      computed here unless ``template`` gives them), to tell the deformation's flaws from its own.
    - clean, flaws: ``verdict`` (not self-intersecting, closed where the template is closed; what is not).
    - n_vertices, n_faces.
    Raises InvalidMeshError naming ``name`` for non-finite or mismatched input.
    """
    v, f, r = _checked(vertices, faces, rest_vertices, name)
    vol, rest_vol = float(enclosed_volume(v, f)), float(enclosed_volume(r, f))
    rest_area, rest_cross = _face_geometry(r, f)
    area, cross = _face_geometry(v, f)
    collapsed = area < area_eps * rest_area.mean()
    rot = _best_rotation(r, v)
    flipped = ~collapsed & (np.einsum("ij,ij->i", cross, rest_cross @ rot.T) < 0)
    scale = float(np.abs(r).max()) or 1.0
    out: dict[str, Any] = {
        "volume": vol,
        "rest_volume": rest_vol,
        # |rest volume| below 1e-12 x scale^3: nothing enclosed, the ratio would mean nothing.
        "volume_ratio": vol / rest_vol if abs(rest_vol) > 1e-12 * scale**3 else math.nan,
        "collapsed_faces": int(collapsed.sum()),
        "flipped_faces": int(flipped.sum()),
        "degenerate_faces": int((collapsed | flipped).sum()),
    }
    welded = weld_ids(r)
    pairs = self_intersecting_pairs(v, f, vertex_ids=welded, skip_faces=collapsed)
    out["self_intersecting_pairs"] = int(len(pairs))
    out["self_intersects"] = bool(len(pairs))
    out["closed"] = bool(closed_surface(f, welded) and not collapsed.any())
    own = template_state(r, f, area_eps, name) if template is None else template
    out["template_closed"] = bool(own["template_closed"])
    out["template_self_intersects"] = bool(own["template_self_intersects"])
    out["clean"], out["flaws"] = verdict(out)
    out["n_vertices"] = int(len(v))
    out["n_faces"] = int(len(f))
    return out
