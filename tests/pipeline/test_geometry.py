"""Known-answer tests of the geometry steps (pipeline/geometry/)."""

from __future__ import annotations

import ast
import glob
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import trimesh

from pipeline import geometry as geo
from pipeline.errors import InvalidMeshError


def box(extents=(1.0, 2.0, 3.0), center=(0.0, 0.0, 0.0), subdivisions=0):
    m = trimesh.creation.box(extents=extents)
    for _ in range(subdivisions):
        m = m.subdivide()
    return np.asarray(m.vertices, dtype=np.float64) + np.asarray(center), np.asarray(m.faces, dtype=np.int64)


def sphere(radius=1.0, subdivisions=4):
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


# ---------------------------------------------------------------------------------------------
# Topology and measures
# ---------------------------------------------------------------------------------------------


def test_topology_of_box_sphere_torus():
    v, f = box()
    t = geo.mesh_topology(f)
    assert t.closed_manifold and t.n_components == 1 and t.genus == 0 and t.euler == 2
    assert geo.mesh_volume(v, f) == pytest.approx(6.0)
    torus = trimesh.creation.torus(major_radius=1.0, minor_radius=0.3)
    t = geo.mesh_topology(torus.faces)
    assert t.closed_manifold and t.genus == 1
    v2, f2 = sphere()
    two = geo.mesh_topology(np.concatenate([f2, f2 + len(v2)]))
    assert two.closed_manifold and two.n_components == 2 and two.genus == 0


def test_topology_detects_holes_flips_and_bow_ties():
    v, f = box()
    assert not geo.mesh_topology(f[1:]).watertight
    flipped = f.copy()
    flipped[0] = flipped[0, ::-1]
    t = geo.mesh_topology(flipped)
    assert t.watertight and not t.winding_consistent
    # Two tetrahedra sharing one vertex: every edge has two faces, but the vertex has two fans.
    tet = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
    bow = np.concatenate([tet, np.where(tet == 0, 0, tet + 3)])
    t = geo.mesh_topology(bow)
    assert t.watertight and t.winding_consistent and not t.manifold_vertices and t.genus is None


# ---------------------------------------------------------------------------------------------
# Cleaning
# ---------------------------------------------------------------------------------------------


def test_clean_merges_soup_and_drops_degenerate_duplicate_unreferenced():
    v, f = box()
    soup_v = v[f].reshape(-1, 3)  # STL-like: three own vertices per triangle
    soup_f = np.arange(len(soup_v)).reshape(-1, 3)
    labels = np.arange(len(f), dtype=np.int32)
    # + a duplicate of face 0, a zero-area face, an unreferenced vertex.
    soup_v = np.concatenate([soup_v, [[0.1, 0.1, 0.1], [9.0, 9.0, 9.0]]])
    n = len(soup_v)
    soup_f = np.concatenate([soup_f, soup_f[:1], [[0, 1, 0]], [[n - 2, n - 2, 0]]])
    labels = np.concatenate([labels, [100, 101, 102]]).astype(np.int32)
    cv, cf, cl, stats = geo.clean_mesh(soup_v, soup_f, labels, "soup")
    assert len(cv) == 8 and len(cf) == 12
    assert geo.mesh_topology(cf).closed_manifold
    np.testing.assert_array_equal(cl, np.arange(12))  # the first of the duplicates is kept
    assert stats["duplicate_faces"] == 1 and stats["degenerate_faces"] == 2
    assert stats["unreferenced_vertices"] == 2  # with the vertex only a degenerate face used


@pytest.mark.parametrize(
    "mutate, words",
    [
        (lambda v, f: (np.where(np.arange(len(v))[:, None] == 3, np.nan, v), f), "non-finite"),
        (lambda v, f: (v, np.concatenate([f, [[0, 1, 99]]])), "out of range"),
        (lambda v, f: (v, f[:0]), "no triangles"),
        (lambda v, f: (v[:0], f), "no usable vertices"),
    ],
)
def test_clean_rejects_bad_input_naming_the_source(mutate, words):
    v, f = box()
    with pytest.raises(InvalidMeshError, match=words) as info:
        geo.clean_mesh(*mutate(v, f), None, "shapes/bad.obj")
    assert info.value.source == "shapes/bad.obj"


# ---------------------------------------------------------------------------------------------
# Normalisation
# ---------------------------------------------------------------------------------------------


def test_normalise_known_box_exactly():
    v, _ = box(extents=(2.0, 4.0, 1.0), center=(1.0, -2.0, 3.0))
    nv, center, scale = geo.normalise_to_unit_cube(v)
    np.testing.assert_array_equal(center, [1.0, -2.0, 3.0])
    assert scale == 0.25
    np.testing.assert_array_equal(nv.min(axis=0), [-0.25, -0.5, -0.125])
    np.testing.assert_array_equal(nv.max(axis=0), [0.25, 0.5, 0.125])
    np.testing.assert_allclose(nv / scale + center, v, atol=1e-15)


# ---------------------------------------------------------------------------------------------
# Inside test and sampling
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("subdivisions, shell", [(2, 0.02), (4, 0.01)])  # exact and fast paths
def test_inside_test_on_sphere_matches_analytic(subdivisions, shell):
    r = 0.4
    v, f = sphere(radius=r, subdivisions=subdivisions)
    assert (len(f) <= geo.EXACT_WINDING_MAX_FACES) == (subdivisions == 2)
    pts = np.random.default_rng(0).uniform(-0.55, 0.55, (20000, 3))
    dist = np.linalg.norm(pts, axis=1)
    away = np.abs(dist - r) > shell  # wider than the facets' deviation from the sphere
    inside = geo.inside_mesh(v, f, pts)
    accuracy = np.mean(inside[away] == (dist[away] < r))
    assert accuracy > 0.999
    # The winding number is ~1 inside and ~0 outside, not just on the right side of 0.5.
    w = geo.winding_number(v, f, pts[away])
    assert np.all(np.minimum(np.abs(w), np.abs(w - 1)) < 0.05)


def test_surface_samples_lie_on_surface_with_unit_normals_and_area_weights():
    v, f = box(extents=(1.0, 2.0, 3.0))
    labels = (geo.face_normals(v, f) @ [1, 2, 3]).round().astype(np.int32)  # one label per side
    s = geo.sample_surface(v, f, 30000, np.random.default_rng(1), labels)
    dist, idx = geo.closest_faces(v, f, s.points)
    assert dist.max() < 1e-12
    np.testing.assert_allclose(np.linalg.norm(s.normals, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(s.normals, geo.face_normals(v, f)[s.face_index], atol=1e-12)
    np.testing.assert_array_equal(s.labels, labels[s.face_index])
    # Area weighting: the two 2x3 sides hold 12/22 of the area.
    on_x = np.abs(np.abs(s.points[:, 0]) - 0.5) < 1e-12
    assert on_x.mean() == pytest.approx(12 / 22, abs=0.015)
    # Deterministic for the generator's seed.
    again = geo.sample_surface(v, f, 30000, np.random.default_rng(1), labels)
    np.testing.assert_array_equal(s.points, again.points)


def test_occupancy_samples_layout_and_fraction():
    v, f = sphere(radius=0.3)
    occ = geo.sample_occupancy(v, f, 20000, np.random.default_rng(2), 0.25, 0.01, padding=0.1)
    assert occ.points.shape == (20000, 3) and occ.occupancy.dtype == bool and occ.n_uniform == 15000
    uniform = occ.points[: occ.n_uniform]
    assert np.abs(uniform).max() <= 0.55
    expected = geo.mesh_volume(v, f) / 1.1**3
    p = occ.occupancy[: occ.n_uniform].mean()
    assert p == pytest.approx(expected, abs=4 * np.sqrt(expected * (1 - expected) / occ.n_uniform))
    near = occ.points[occ.n_uniform :]
    assert np.abs(np.linalg.norm(near, axis=1) - 0.3).mean() < 0.02
    # Near-surface points fall on both sides.
    assert 0.3 < occ.occupancy[occ.n_uniform :].mean() < 0.7


# ---------------------------------------------------------------------------------------------
# Watertight repair
# ---------------------------------------------------------------------------------------------


def test_watertight_keeps_closed_mesh_and_flips_inverted_one():
    v, f = box()
    res = geo.make_watertight(v, f[:, ::-1], np.arange(12, dtype=np.int32), "inverted")
    assert res.method == "keep"
    assert geo.mesh_volume(res.vertices, res.faces) == pytest.approx(6.0)
    np.testing.assert_array_equal(res.face_labels, np.arange(12))


def test_watertight_keeps_inward_cavity():
    vo, fo = sphere(1.0, 3)
    vi, fi = sphere(0.5, 3)
    v = np.concatenate([vo, vi])
    f = np.concatenate([fo, (fi + len(vo))[:, ::-1]])  # a hollow ball: inner shell faces inwards
    res = geo.make_watertight(v, f, None, "hollow")
    assert res.method == "keep"
    assert geo.mesh_volume(res.vertices, res.faces) == pytest.approx(
        geo.mesh_volume(vo, fo) - geo.mesh_volume(vi, fi), rel=1e-9
    )


def test_box_with_hole_made_watertight_by_repair():
    v, f = box(subdivisions=2)
    holed = np.delete(f, [3, 4, 5, 40], axis=0)
    assert not geo.mesh_topology(holed).watertight
    res = geo.make_watertight(v, holed, None, "holed-box")
    assert res.method == "pymeshlab"
    assert geo.mesh_topology(res.faces).closed_manifold
    assert geo.mesh_volume(res.vertices, res.faces) == pytest.approx(6.0, rel=0.01)


def test_big_hole_made_watertight_by_winding_remesh_keeping_labels():
    v, f = box(subdivisions=3)
    centroids = v[f].mean(axis=1)
    labels = (centroids[:, 2] > 0).astype(np.int32)
    # Remove a patch of one side: the winding number fills it.
    cut = (np.abs(centroids[:, 0] - 0.5) < 1e-9) & (np.abs(centroids[:, 1]) < 0.6) & (np.abs(centroids[:, 2]) < 0.9)
    res = geo.make_watertight(v, f[~cut], labels[~cut], "holed", remesh_resolution=48, methods=("winding_remesh",))
    assert res.method == "winding_remesh"
    # Every face inverted: the same solid (the remesh uses |winding number|).
    inv = geo.make_watertight(v, f[~cut][:, ::-1], None, "inv", remesh_resolution=48, methods=("winding_remesh",))
    assert geo.mesh_volume(inv.vertices, inv.faces) == pytest.approx(6.0, rel=0.03)
    assert geo.mesh_topology(res.faces).closed_manifold
    assert geo.mesh_volume(res.vertices, res.faces) == pytest.approx(6.0, rel=0.03)
    rc = res.vertices[res.faces].mean(axis=1)
    clear = np.abs(rc[:, 2]) > 0.2
    np.testing.assert_array_equal(res.face_labels[clear], (rc[clear, 2] > 0).astype(np.int32))


def test_overlapping_closed_parts_are_unioned():
    v1, f1 = box(extents=(2, 2, 2), center=(1, 1, 1))
    v2, f2 = box(extents=(2, 2, 2), center=(2, 2, 2))
    v = np.concatenate([v1, v2])
    f = np.concatenate([f1, f2 + len(v1)])
    labels = np.repeat([0, 1], 12).astype(np.int32)
    res = geo.make_watertight(v, f, labels, "two-boxes")
    assert res.stats.get("unioned_overlaps")
    t = geo.mesh_topology(res.faces)
    assert t.closed_manifold and t.n_components == 1
    assert geo.mesh_volume(res.vertices, res.faces) == pytest.approx(15.0, rel=1e-5)
    assert set(np.unique(res.face_labels)) == {0, 1}
    # Disjoint closed parts are kept as they are.
    v3, f3 = box(center=(10, 0, 0))
    apart = geo.make_watertight(np.concatenate([v1, v3]), np.concatenate([f1, f3 + 8]), None, "apart")
    assert not apart.stats.get("unioned_overlaps") and len(apart.faces) == 24


def test_open_sheet_cannot_be_made_watertight():
    # A flat square: nothing to close into a volume.
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    with pytest.raises(InvalidMeshError, match="cannot be made watertight") as info:
        geo.make_watertight(v, f, None, "sheet.obj", methods=("keep", "winding_remesh"), remesh_resolution=16)
    assert info.value.source == "sheet.obj"


def test_random_triangle_soup_is_refused():
    rng = np.random.default_rng(0)
    centers = rng.uniform(-1, 1, (300, 1, 3))
    v = (centers + rng.normal(0, 0.05, (300, 3, 3))).reshape(-1, 3)
    f = np.arange(900).reshape(-1, 3)
    with pytest.raises(InvalidMeshError, match="cannot be made watertight.*winding") as info:
        geo.make_watertight(v, f, None, "soup.ply", remesh_resolution=48)
    assert info.value.source == "soup.ply"


def test_clean_never_fuses_coincident_vertices_of_closed_parts():
    # Two cubes touching at one corner, each with its own copy of the corner vertex.
    v1, f1 = box(extents=(1, 1, 1), center=(0.5, 0.5, 0.5))
    v2, f2 = box(extents=(1, 1, 1), center=(-0.5, -0.5, -0.5))
    v, f = np.concatenate([v1, v2]), np.concatenate([f1, f2 + 8])
    cv, cf, _, stats = geo.clean_mesh(v, f, None, "corner")
    assert len(cv) == 16 and stats["merged_vertices"] == 0
    assert geo.mesh_topology(cf).closed_manifold


# ---------------------------------------------------------------------------------------------
# Simplification and label transfer
# ---------------------------------------------------------------------------------------------


def test_labels_carried_through_simplification():
    v, f = sphere(radius=0.5, subdivisions=4)  # 5120 faces
    centroids = v[f].mean(axis=1)
    labels = (centroids[:, 0] > 0.1).astype(np.int32)  # two parts, split off the symmetry plane
    res = geo.simplify_mesh(v, f, labels, 500, "sphere")
    assert res.stats["simplified"] and len(res.faces) <= 520
    assert geo.mesh_topology(res.faces).closed_manifold
    assert geo.mesh_volume(res.vertices, res.faces) == pytest.approx(geo.mesh_volume(v, f), rel=0.03)
    sc = res.vertices[res.faces].mean(axis=1)
    assert set(np.unique(res.face_labels)) == {0, 1}
    # Right spatial split away from the boundary, and agreement with the nearest original face.
    clear = np.abs(sc[:, 0] - 0.1) > 0.08
    np.testing.assert_array_equal(res.face_labels[clear], (sc[clear, 0] > 0.1).astype(np.int32))
    _, nearest = geo.closest_faces(v, f, sc)
    assert np.mean(res.face_labels == labels[nearest]) > 0.97


def test_simplify_keeps_small_mesh_and_reports_it():
    v, f = box()
    res = geo.simplify_mesh(v, f, None, 100, "box")
    assert not res.stats["simplified"] and len(res.faces) == 12


def test_transfer_face_labels_identity():
    v, f = sphere(subdivisions=2)
    labels = np.random.default_rng(0).integers(0, 4, len(f)).astype(np.int32)
    np.testing.assert_array_equal(geo.transfer_face_labels(v, f, labels, v, f), labels)


# ---------------------------------------------------------------------------------------------
# Native libraries called from a worker thread (Dask runs tasks in a thread pool)
# ---------------------------------------------------------------------------------------------

# Runs in a fresh interpreter, so that pymeshlab is first imported on the worker thread. Every rung
# of the watertight ladder, the union, simplification, both winding numbers and closest faces run
# on a thread that ends before the process does.
_WORKER_THREAD_SCRIPT = textwrap.dedent(
    """
    import sys, threading
    import numpy as np, trimesh
    from pipeline import geometry as geo

    def box(extents, center=(0.0, 0.0, 0.0), subdivisions=0):
        m = trimesh.creation.box(extents=extents)
        for _ in range(subdivisions):
            m = m.subdivide()
        return np.asarray(m.vertices) + np.asarray(center), np.asarray(m.faces, dtype=np.int64)

    def work(out):
        v, f = box((1.0, 2.0, 3.0), subdivisions=2)
        out.append(geo.make_watertight(v, np.delete(f, [3, 4, 5, 40], axis=0), None, "holed").method)
        v, f = box((1.0, 1.0, 1.0), subdivisions=2)
        out.append(geo.make_watertight(v, f[8:], None, "open", 16, methods=("winding_remesh",)).method)
        v1, f1 = box((2, 2, 2), (1, 1, 1))
        v2, f2 = box((2, 2, 2), (2, 2, 2))
        two = geo.make_watertight(np.concatenate([v1, v2]), np.concatenate([f1, f2 + 8]), None, "two")
        out.append(bool(two.stats.get("unioned_overlaps")))
        s = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
        sv, sf = np.asarray(s.vertices), np.asarray(s.faces, dtype=np.int64)
        labels = (sv[sf].mean(axis=1)[:, 0] > 0).astype(np.int32)
        out.append(bool(geo.simplify_mesh(sv, sf, labels, 300, "sphere").stats["simplified"]))
        pts = np.random.default_rng(0).uniform(-0.6, 0.6, (20000, 3))
        for exact in (True, False):
            out.append(round(float(geo.inside_mesh(sv, sf, pts).mean() if exact else
                                   (geo.winding_number(sv, sf, pts, exact=False) > 0.5).mean()), 2))
        out.append(round(float(geo.closest_faces(sv, sf, pts)[0].max()), 1))

    out = []
    t = threading.Thread(target=work, args=(out,))
    t.start()
    t.join()
    print(out, "pymeshlab" in sys.modules)
    """
)


def _debug_malloc_env() -> dict:
    """Environment that makes glibc check its heap on every call, so that a corruption aborts the
    process instead of passing unnoticed (glibc >= 2.34 needs its debug allocator preloaded)."""
    env = dict(os.environ, MALLOC_CHECK_="3", PYTHONPATH=str(Path(__file__).resolve().parents[2]))
    debug = sorted(glob.glob("/usr/lib/*/libc_malloc_debug.so.0") + glob.glob("/lib*/libc_malloc_debug.so.0"))
    if debug:
        env["LD_PRELOAD"] = debug[0]
    return env


def test_native_calls_on_a_worker_thread_leave_the_heap_intact():
    # Regression: pymeshlab first imported on a thread that ended before the process wrote into
    # freed Qt thread data at exit ("malloc_consolidate(): unaligned fastbin chunk detected").
    proc = subprocess.run(
        [sys.executable, "-c", _WORKER_THREAD_SCRIPT],
        env=_debug_malloc_env(),
        cwd=Path(__file__).resolve().parents[2],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, f"exit code {proc.returncode}, stderr:\n{proc.stderr[-2000:]}"
    assert "malloc" not in proc.stderr and "corrupted" not in proc.stderr, proc.stderr[-2000:]
    # The work really ran on the thread and gave the known answers: pymeshlab repair, winding
    # remesh, union, simplification; the sphere of radius 0.5 fills 4/3 pi 0.5^3 / 1.2^3 = 30% of the
    # cube [-0.6, 0.6]^3 by both winding numbers; the farthest corner is sqrt(3) 0.6 - 0.5 = 0.54 away.
    results, imported = proc.stdout.rsplit(" ", 1)
    assert ast.literal_eval(results) == ["pymeshlab", "winding_remesh", True, True, 0.3, 0.3, 0.5]
    assert imported.strip() == "True"
