"""Repair: validate and clean a raw mesh, then make it a closed, consistently wound 2-manifold.

The watertight ladder keeps a mesh that is already closed, else repairs it with pymeshlab, else remeshes
the 0.5 level set of its generalised winding number with manifold3d; overlapping closed parts are
unioned. Functions that can fail on bad input take a ``source`` string (the file or shape id) and raise
``InvalidMeshError(source, reason)``.
"""

from __future__ import annotations

import sys
import threading
from dataclasses import dataclass, field

import manifold3d
import numpy as np

from pipeline.errors import InvalidMeshError
from pipeline.geometry.measures import (
    MeshTopology,
    as_mesh_arrays,
    closest_faces,
    face_areas,
    face_components,
    mesh_topology,
    mesh_volume,
    transfer_face_labels,
    winding_number,
)
from pipeline.geometry.sampling import sample_surface

# Relative to the bounding-box diagonal: vertices on open edges closer than this are one vertex,
# faces with an area below (this * diagonal)^2 are degenerate.
MERGE_TOLERANCE = 1e-7


def _open_edge_vertices(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Mask (V,) of vertices on an edge that only one face uses."""
    e = np.sort(np.stack([faces, np.roll(faces, -1, axis=1)], axis=2).reshape(-1, 2), axis=1)
    uniq, counts = np.unique(e[:, 0] * n_vertices + e[:, 1], return_counts=True)
    open_edges = uniq[counts == 1]
    mask = np.zeros(n_vertices, dtype=bool)
    mask[open_edges // n_vertices] = True
    mask[open_edges % n_vertices] = True
    return mask


def clean_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    face_labels: np.ndarray | None = None,
    source: str = "mesh",
    merge_tolerance: float = MERGE_TOLERANCE,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """Validate a triangle mesh and remove what no later step can use.

    Checks: non-empty, finite coordinates, face indices in range (each failure raises
    InvalidMeshError naming ``source``). Then merges vertices on open edges that are closer than
    ``merge_tolerance`` times the bounding-box diagonal (welding soups, stitching cracks; vertices
    of closed regions are never merged), drops faces that are degenerate (repeated vertex, zero
    area) or duplicate (same vertex set; the first is kept), and drops unreferenced vertices.
    Labels follow every face filter.

    Returns (vertices (V', 3) float64, faces (F', 3) int64, labels (F',) int32, stats dict).
    """
    v, f, labels = as_mesh_arrays(vertices, faces, face_labels, source)
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        raise InvalidMeshError(
            source,
            f"{int(bad.sum())} vertices have non-finite coordinates (first: vertex {int(np.argmax(bad))})",
        )
    if f.min() < 0 or f.max() >= len(v):
        worst = int(f.min()) if f.min() < 0 else int(f.max())
        raise InvalidMeshError(source, f"face index {worst} out of range for {len(v)} vertices")
    stats = {"input_vertices": len(v), "input_faces": len(f)}

    lo, hi = v[f.reshape(-1)].min(axis=0), v[f.reshape(-1)].max(axis=0)
    diag = float(np.linalg.norm(hi - lo))
    if diag == 0.0:
        raise InvalidMeshError(source, "all vertices coincide (zero-size mesh)")

    def drop_degenerate_and_duplicates(f, labels, min_area):
        keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])
        if min_area is not None:
            keep &= face_areas(v, f) > min_area
        f, labels = f[keep], labels[keep]
        _, first_face = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
        first_face = np.sort(first_face)
        return (
            f[first_face],
            labels[first_face],
            int((~keep).sum()),
            len(keep) - int((~keep).sum()) - len(first_face),
        )

    # Duplicates first: a face listed twice would hide the open edges that the merge looks for.
    f, labels, n_degenerate, n_duplicate = drop_degenerate_and_duplicates(f, labels, None)
    # Weld and stitch cracks: vertices closer than the tolerance are merged only where they sit on
    # open edges (all of them in an STL-like soup), so that two distinct vertices of an already
    # closed surface, even at the same position, are never fused into a non-manifold pinch.
    stats["unreferenced_vertices"] = int(len(v) - len(np.unique(f)))
    stats["merged_vertices"] = 0
    on_open = _open_edge_vertices(f, len(v))
    if on_open.any():
        bidx = np.flatnonzero(on_open)
        q = np.round((v[bidx] - lo) / (merge_tolerance * diag)).astype(np.int64)
        _, first_b, inv_b = np.unique(q, axis=0, return_index=True, return_inverse=True)
        target = np.arange(len(v))
        target[bidx] = bidx[first_b][inv_b.reshape(-1)]
        f = target[f]
        stats["merged_vertices"] = int(len(bidx) - len(first_b))
    f, labels, n_deg2, n_dup2 = drop_degenerate_and_duplicates(f, labels, (merge_tolerance * diag) ** 2)
    stats["degenerate_faces"] = n_degenerate + n_deg2
    stats["duplicate_faces"] = n_duplicate + n_dup2
    if len(f) == 0:
        raise InvalidMeshError(source, "no non-degenerate triangles")

    used = np.unique(f)
    remap = np.full(len(v), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    v, f = v[used], remap[f]
    stats["vertices"] = len(v)
    stats["faces"] = len(f)
    return v, f, labels, stats


# --------------------------------------------------------------------------------------------
# Watertight repair
# --------------------------------------------------------------------------------------------


def orient_outward(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, int]:
    """Flip inward-facing closed components of a consistently wound closed mesh.

    A component with negative volume is flipped unless it lies inside another component (a
    cavity, which must face inwards). Returns (faces (F, 3), number of components flipped).
    """
    comp = face_components(faces)
    n_comp = comp.max() + 1
    faces = faces.copy()
    if n_comp == 1:
        if mesh_volume(vertices, faces) < 0:
            return faces[:, ::-1].copy(), 1
        return faces, 0
    vols = np.array([mesh_volume(vertices, faces[comp == c]) for c in range(n_comp)])
    flipped = 0
    for c in np.flatnonzero(vols < 0):
        others = faces[comp != c]
        probe = vertices[faces[comp == c][0, 0]][None]
        # |w| rather than w: the other components may themselves still face inwards.
        if abs(winding_number(vertices, others, probe, exact=False)[0]) > 0.5:
            continue
        faces[comp == c] = faces[comp == c][:, ::-1]
        flipped += 1
    return faces, flipped


@dataclass
class WatertightResult:
    """A closed, consistently wound, vertex-manifold mesh and how it was obtained."""

    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int64
    face_labels: np.ndarray  # (F,) int32
    method: str  # the rung that succeeded: "keep" | "pymeshlab" | "winding_remesh"
    stats: dict = field(default_factory=dict)


_PYMESHLAB_LOCK = threading.Lock()


def _pymeshlab():
    """The pymeshlab module, imported on a thread that lives as long as the process.

    Importing pymeshlab loads MeshLab's plugins as Qt5 QObjects that belong to the importing
    thread and hold references to Qt's per-thread data of it (QThreadData). If that thread ends
    before the process (a thread pool's worker, e.g. in Dask), Qt drops the thread's own reference
    at thread exit; then at process exit MeshLab's static PluginManager unloads the plugins, the
    count reaches zero in one plugin's destructor (the block is freed) and the next QObject
    destructors decrement it again: writes into freed memory that corrupt the C heap (glibc then
    aborts, e.g. "malloc_consolidate(): unaligned fastbin chunk detected"; found with valgrind).
    The main thread never ends before the process, so it imports directly; any other thread hands
    the import to a daemon thread that then parks for good. Filters may run on any thread after.
    """
    with _PYMESHLAB_LOCK:
        if "pymeshlab" in sys.modules or threading.current_thread() is threading.main_thread():
            import pymeshlab

            return pymeshlab
        done = threading.Event()
        outcome: dict = {}

        def import_and_park() -> None:
            try:
                import pymeshlab

                outcome["module"] = pymeshlab
            except BaseException as exc:  # re-raised in the calling thread
                outcome["error"] = exc
            done.set()
            if "module" in outcome:
                threading.Event().wait()  # keep Qt's data for this thread alive until the process ends

        threading.Thread(target=import_and_park, name="pymeshlab-owner", daemon=True).start()
        done.wait()
        if "error" in outcome:
            raise outcome["error"]
        return outcome["module"]


def _pymeshlab_repair(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pymeshlab = _pymeshlab()
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=vertices, face_matrix=faces.astype(np.int32)))
    ms.meshing_remove_duplicate_vertices()
    ms.meshing_remove_duplicate_faces()
    ms.meshing_remove_null_faces()
    ms.meshing_repair_non_manifold_edges(method="Remove Faces")
    ms.meshing_repair_non_manifold_vertices()
    ms.meshing_remove_unreferenced_vertices()
    # Every hole, whatever its size: large holes are closed by a flat-ish fill, which beats a remesh.
    ms.meshing_close_holes(maxholesize=max(30, 3 * len(faces)), selfintersection=False)
    ms.meshing_repair_non_manifold_edges(method="Remove Faces")
    ms.meshing_repair_non_manifold_vertices()
    ms.meshing_re_orient_faces_coherently()
    m = ms.current_mesh()
    return np.asarray(m.vertex_matrix(), dtype=np.float64), np.asarray(m.face_matrix(), dtype=np.int64)


def _winding_remesh(vertices: np.ndarray, faces: np.ndarray, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """Iso-surface w = 0.5 of the generalised winding number, extracted by manifold3d's level set.

    The winding number bridges holes (it is ~0.5 across them), its absolute value does not care
    whether the input faces outwards or inwards, and manifold3d's marching tetrahedra always
    return a closed 2-manifold. Detail below one grid cell is lost.
    """
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    h = float((hi - lo).max()) / resolution
    lo_g = lo - 2 * h
    n = np.ceil((hi + 2 * h - lo_g) / h).astype(np.int64) + 1
    axes = [lo_g[i] + h * np.arange(n[i]) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    # Approximate on purpose: lattice points can lie exactly on the input's planes.
    w = (np.abs(winding_number(vertices, faces, grid, exact=False)) - 0.5).reshape(tuple(n))
    # manifold3d calls back once per lattice point: trilinear interpolation of the grid in plain
    # Python on nested lists is the fastest callback (~2 us per call).
    wl = w.tolist()
    lx, ly, lz = lo_g.tolist()
    inv = 1.0 / h
    nx, ny, nz = (n - 1).tolist()

    def field_at(x: float, y: float, z: float) -> float:
        fx, fy, fz = (x - lx) * inv, (y - ly) * inv, (z - lz) * inv
        i, j, k = int(fx), int(fy), int(fz)
        if i < 0 or j < 0 or k < 0 or i >= nx or j >= ny or k >= nz:
            return -0.5
        dx, dy, dz = fx - i, fy - j, fz - k
        a, b = wl[i], wl[i + 1]
        a0, a1, b0, b1 = a[j], a[j + 1], b[j], b[j + 1]
        c00 = a0[k] + (a0[k + 1] - a0[k]) * dz
        c01 = a1[k] + (a1[k + 1] - a1[k]) * dz
        c10 = b0[k] + (b0[k + 1] - b0[k]) * dz
        c11 = b1[k] + (b1[k + 1] - b1[k]) * dz
        c0 = c00 + (c01 - c00) * dy
        c1 = c10 + (c11 - c10) * dy
        return c0 + (c1 - c0) * dx

    bounds = list(lo_g + h) + list(lo_g + h * (n - 2))
    solid = manifold3d.Manifold.level_set(field_at, bounds, h)
    mesh = solid.to_mesh()
    return np.asarray(mesh.vert_properties[:, :3], dtype=np.float64), np.asarray(mesh.tri_verts, dtype=np.int64)


def _union_components(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Boolean union of overlapping closed components (ShapeNet-style models built from
    interpenetrating parts), removing the internal surfaces. None when there is nothing to union
    or manifold3d refuses the input."""
    comp = face_components(faces)
    n_comp = int(comp.max()) + 1
    if n_comp < 2 or n_comp > 5000:
        return None
    solids, total = [], 0.0
    for c in range(n_comp):
        fc = faces[comp == c]
        used = np.unique(fc)
        remap = np.zeros(len(vertices), dtype=np.int64)
        remap[used] = np.arange(len(used))
        vol = mesh_volume(vertices, fc)
        if vol <= 0:  # a cavity: a union would fill it
            return None
        total += vol
        mesh = manifold3d.Mesh(
            vert_properties=np.ascontiguousarray(vertices[used], dtype=np.float32),
            tri_verts=np.ascontiguousarray(remap[fc], dtype=np.uint32),
        )
        solid = manifold3d.Manifold(mesh)
        if solid.status() != manifold3d.Error.NoError:
            return None
        solids.append(solid)
    union = manifold3d.Manifold.batch_boolean(solids, manifold3d.OpType.Add)
    if union.status() != manifold3d.Error.NoError or union.is_empty():
        return None
    # Disjoint parts: keep the input exactly (manifold3d works in float32).
    if union.volume() > total * (1 - 1e-4):
        return None
    out = union.to_mesh()
    return np.asarray(out.vert_properties[:, :3], dtype=np.float64), np.asarray(out.tri_verts, dtype=np.int64)


def _finish(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Tidy a repaired, remeshed or simplified candidate; None unless it is a closed, consistently
    wound manifold with positive volume.

    Vertices are NOT merged by position here: a repair may legitimately split a bow-tie vertex
    into two coincident ones, and merging them back would undo it. Flat closed components (zero
    volume, e.g. a fin closed onto itself by hole filling) are dropped.
    """
    v = np.asarray(v, dtype=np.float64)
    f = np.asarray(f, dtype=np.int64).reshape(-1, 3)
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
    if len(f) == 0 or not np.isfinite(v).all():
        return None
    if not mesh_topology(f).closed_manifold:
        return None
    comp = face_components(f)
    if comp.max() > 0:
        extent = float(np.ptp(v[f.reshape(-1)], axis=0).max())
        vols = np.array([mesh_volume(v, f[comp == c]) for c in range(comp.max() + 1)])
        flat = np.abs(vols) <= 1e-9 * extent**3
        if flat.all():
            return None
        f = f[~flat[comp]]
    used = np.unique(f)
    remap = np.full(len(v), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    v, f = v[used], remap[f]
    f, _ = orient_outward(v, f)
    if mesh_volume(v, f) <= 0:
        return None
    return v, f


def _drop_specks(v: np.ndarray, f: np.ndarray, rel_volume: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Remove closed components whose volume is below ``rel_volume`` of the whole (level-set
    specks around noisy or open parts)."""
    comp = face_components(f)
    if comp.max() == 0:
        return v, f
    vols = np.array([mesh_volume(v, f[comp == c]) for c in range(comp.max() + 1)])
    keep = np.abs(vols) >= rel_volume * np.abs(vols).sum()
    f = f[keep[comp]]
    used = np.unique(f)
    remap = np.full(len(v), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return v[used], remap[f]


def _surface_coverage(
    v: np.ndarray, f: np.ndarray, v2: np.ndarray, f2: np.ndarray, tolerance: float, n: int = 4000
) -> float:
    """Fraction of the area of mesh (v, f) lying within ``tolerance`` of mesh (v2, f2)."""
    pts = sample_surface(v, f, n, np.random.default_rng(0)).points
    dist, _ = closest_faces(v2, f2, pts)
    return float(np.mean(dist <= tolerance))


# The rungs of make_watertight's ladder: rung(v, f, topology, stats, remesh_resolution, min_remesh_coverage)
# -> a closed mesh with positive volume (vertices, faces), or None with the reason in stats.
def _keep_closed(v, f, topo, stats, resolution, min_coverage):
    """A mesh already closed and manifold, its inward components flipped."""
    if not topo.closed_manifold:
        return None
    f2, flipped = orient_outward(v, f)
    stats["flipped_components"] = flipped
    return (v, f2) if mesh_volume(v, f2) > 0 else None


def _pymeshlab_rung(v, f, topo, stats, resolution, min_coverage):
    """pymeshlab's repair: non-manifold edges and vertices, every hole closed, coherent orientation."""
    try:
        return _finish(*_pymeshlab_repair(v, f))
    except Exception as exc:  # pymeshlab raises its own untyped errors on odd input
        stats["pymeshlab_error"] = f"{type(exc).__name__}: {exc}"
        return None


def _winding_remesh_rung(v, f, topo, stats, resolution, min_coverage):
    """The 0.5 level set of the generalised winding number, refused when it misses the input surface."""
    remeshed = _winding_remesh(v, f, resolution)
    if len(remeshed[1]) == 0:
        stats["winding_remesh_error"] = "empty level set (an open surface that encloses no volume?)"
        return None
    candidate = _finish(*remeshed)
    if candidate is None:
        stats["winding_remesh_error"] = "the winding-number level set encloses no volume"
        return None
    candidate = _drop_specks(*candidate)
    # An open surface (a range scan, a single sheet) gives a spotty level set that
    # misses most of the input: refuse it rather than store a wrong shape.
    cell = float(np.ptp(v, axis=0).max()) / resolution
    coverage = _surface_coverage(v, f, *candidate, tolerance=1.5 * cell)
    stats["remesh_coverage"] = round(coverage, 4)
    if coverage < min_coverage:
        stats["winding_remesh_error"] = (
            f"the remeshed surface covers only {coverage:.0%} of the input surface "
            "(an open surface such as a range scan or a single sheet?)"
        )
        return None
    return candidate


WATERTIGHT_RUNGS = {"keep": _keep_closed, "pymeshlab": _pymeshlab_rung, "winding_remesh": _winding_remesh_rung}
WATERTIGHT_METHODS = tuple(WATERTIGHT_RUNGS)


def _union_overlaps(v: np.ndarray, f: np.ndarray, stats: dict) -> tuple[np.ndarray, np.ndarray]:
    """Several closed components that overlap, unioned with manifold3d (their internal faces removed)."""
    if mesh_topology(f).n_components > 1:
        unioned = _union_components(v, f)
        done = _finish(*unioned) if unioned is not None else None
        if done is not None:
            stats["unioned_overlaps"] = True
            return done
    return v, f


def make_watertight(
    vertices: np.ndarray,
    faces: np.ndarray,
    face_labels: np.ndarray | None = None,
    source: str = "mesh",
    remesh_resolution: int = 96,
    union_overlaps: bool = True,
    methods: tuple[str, ...] = WATERTIGHT_METHODS,
    min_remesh_coverage: float = 0.5,
) -> WatertightResult:
    """Turn a cleaned mesh into a closed, consistently wound, outward-facing 2-manifold.

    Ladder (``methods`` selects and orders the rungs of WATERTIGHT_RUNGS): "keep" a mesh that is already closed and
    manifold (inward components flipped); "pymeshlab" repair (non-manifold edges/vertices, every
    hole closed, coherent orientation); "winding_remesh": the 0.5 level set of the generalised
    winding number at ``remesh_resolution`` cells along the longest side. A result with several
    closed components that overlap is unioned with manifold3d when ``union_overlaps`` (removing the
    internal faces of interpenetrating parts). Labels go to new faces from the nearest old faces.
    A remesh must come within 1.5 grid cells of at least ``min_remesh_coverage`` of the input's
    surface area (an open sheet fails this). Raises InvalidMeshError when no rung gives a closed
    mesh with positive volume.
    """
    unknown = set(methods) - set(WATERTIGHT_METHODS)
    if unknown:
        raise ValueError(f"unknown watertight methods {sorted(unknown)}; valid: {WATERTIGHT_METHODS}")
    v, f, labels = as_mesh_arrays(vertices, faces, face_labels, source)
    topo = mesh_topology(f)
    stats: dict = {"input_topology": _topo_dict(topo), "tried": []}
    candidate, method = None, None
    for method in methods:
        stats["tried"].append(method)
        candidate = WATERTIGHT_RUNGS[method](v, f, topo, stats, remesh_resolution, min_remesh_coverage)
        if candidate is not None:
            break
    if candidate is None:
        detail = "; ".join(f"{k}: {stats[k]}" for k in ("pymeshlab_error", "winding_remesh_error") if k in stats)
        raise InvalidMeshError(
            source,
            f"cannot be made watertight (tried {', '.join(methods)})" + (f": {detail}" if detail else ""),
        )
    stats["method"] = method
    nv, nf = _union_overlaps(*candidate, stats) if union_overlaps else candidate
    changed = method != "keep" or stats.get("unioned_overlaps", False)
    new_labels = transfer_face_labels(v, f, labels, nv, nf) if changed else labels
    stats["faces"] = len(nf)
    return WatertightResult(nv, nf, new_labels, method, stats)


def _topo_dict(t: MeshTopology) -> dict:
    return {
        "watertight": t.watertight,
        "winding_consistent": t.winding_consistent,
        "manifold_vertices": t.manifold_vertices,
        "components": t.n_components,
        "genus": t.genus,
    }
