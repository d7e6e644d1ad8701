"""Metrics against known answers: exact offsets, analytic volumes and occupancies, worst cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from pipeline.errors import InvalidMeshError
from pipeline.geometry import inside_mesh, winding_number
from pipeline.geometry import sample_surface as _sample
from pipeline.metrics import (
    PAPER_TABLE1,
    MeshScores,
    chamfer_l1,
    evaluate_mesh,
    markdown_table,
    normal_consistency,
    point_metrics,
    summarise,
    volumetric_iou,
    worst_chamfer_l1,
)
from shapeflow_model import enclosed_volume


def sample_surface(vertices, faces, n, seed=0, source="mesh"):
    """(points, normals) of the one surface sampler (pipeline.geometry)."""
    s = _sample(vertices, faces, n, seed, source=source)
    return s.points, s.normals


@pytest.fixture(scope="module")
def cube():
    m = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    return np.asarray(m.vertices), np.asarray(m.faces)


@pytest.fixture(scope="module")
def sphere():
    m = trimesh.creation.icosphere(subdivisions=4, radius=0.4)
    return np.asarray(m.vertices), np.asarray(m.faces)


# --- sampling and volume ----------------------------------------------------------------------------


def test_sample_surface_on_surface_outward_deterministic(cube):
    v, f = cube
    p, n = sample_surface(v, f, 20_000, seed=3)
    assert p.shape == n.shape == (20_000, 3)
    np.testing.assert_allclose(np.abs(p).max(axis=1), 0.5, atol=1e-12)  # every point on a face
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-12)
    assert (np.einsum("ij,ij->i", p, n) > 0).all()  # normals point outward
    p2, _ = sample_surface(v, f, 20_000, seed=3)
    np.testing.assert_array_equal(p, p2)
    assert not np.array_equal(p, sample_surface(v, f, 20_000, seed=4)[0])


def test_sample_surface_is_area_weighted():
    # A 4 x 1 x 1 box: the four long faces hold 16/18 of the area.
    m = trimesh.creation.box(extents=(4.0, 1.0, 1.0))
    p, n = sample_surface(m.vertices, m.faces, 90_000, seed=0)
    on_ends = np.abs(n[:, 0]) > 0.5
    assert on_ends.mean() == pytest.approx(2 / 18, abs=0.005)
    # Uniform within a face: the x coordinate on the long faces is uniform on [-2, 2].
    assert np.histogram(p[~on_ends, 0], bins=8, range=(-2, 2))[0].std() / (~on_ends).sum() < 0.01


def test_sample_surface_rejects_meshes_without_area():
    v = np.zeros((3, 3))
    with pytest.raises(InvalidMeshError, match="pred-7: mesh has zero surface area"):
        sample_surface(v, np.array([[0, 1, 2]]), 10, source="pred-7")
    with pytest.raises(InvalidMeshError, match="no faces"):
        sample_surface(v, np.zeros((0, 3), int), 10)


def test_enclosed_volume_cube_batch_and_orientation(cube):
    v, f = cube
    assert enclosed_volume(v, f) == pytest.approx(1.0, abs=1e-12)
    assert enclosed_volume(v + 5.0, f) == pytest.approx(1.0, abs=1e-9)  # translation invariant
    assert enclosed_volume(v, f[:, ::-1]) == pytest.approx(-1.0, abs=1e-12)
    batch = np.stack([v, 2.0 * v, 0.5 * v])
    np.testing.assert_allclose(enclosed_volume(batch, f), [1.0, 8.0, 0.125], atol=1e-12)


# --- Chamfer and normal consistency -------------------------------------------------------------------


def test_chamfer_of_identical_point_sets_is_zero(cube):
    p, _ = sample_surface(*cube, 5000, seed=0)
    out = chamfer_l1(p, p.copy())
    assert out == {"accuracy": 0.0, "completeness": 0.0, "chamfer_l1": 0.0, "chamfer_l1_x10": 0.0}


def test_chamfer_of_a_known_offset_is_exact():
    # Grid spacing 0.1 >> offset: every point's nearest neighbour is its own shifted copy.
    g = np.stack(np.meshgrid(*[np.linspace(-0.5, 0.5, 11)] * 3, indexing="ij"), -1).reshape(-1, 3)
    d = 0.013
    out = chamfer_l1(g + [d, 0.0, 0.0], g)
    assert out["accuracy"] == pytest.approx(d, abs=1e-12)
    assert out["completeness"] == pytest.approx(d, abs=1e-12)
    assert out["chamfer_l1"] == pytest.approx(d, abs=1e-12)
    assert out["chamfer_l1_x10"] == pytest.approx(10 * d, abs=1e-11)


def test_chamfer_is_asymmetric_in_the_right_direction():
    # Prediction = half of the ground truth: perfectly accurate, incomplete.
    gt = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    out = chamfer_l1(gt[:1], gt)
    assert out["accuracy"] == 0.0
    assert out["completeness"] == pytest.approx(0.5)
    assert out["chamfer_l1"] == pytest.approx(0.25)


def test_chamfer_of_two_samples_of_one_surface_is_the_poisson_spacing(sphere):
    # Independent uniform samples of density rho per unit area: the mean nearest-neighbour distance of
    # a planar Poisson process is 1 / (2 sqrt(rho)). This is the floor of any sampled Chamfer.
    v, f = sphere
    n = 20_000
    rho = n / trimesh.Trimesh(v, f, process=False).area
    out = chamfer_l1(sample_surface(v, f, n, seed=0)[0], sample_surface(v, f, n, seed=1)[0])
    assert out["chamfer_l1"] == pytest.approx(0.5 / math.sqrt(rho), rel=0.02)


def test_chamfer_of_a_shifted_unit_cube_surface(cube):
    # Cube surface vs the same cube shifted by d along x, continuous answer in either direction: one x
    # face is exactly d away, the other d - 2 d^2 on average (near its border the side faces are
    # closer), and on each side face a strip of width d is d/2 away on average, the rest coincides:
    # (d + d - 2 d^2 + 4 d^2 / 2) / 6 = d / 3 + O(d^3). Where the surfaces coincide (4/6 (1 - d) of the
    # area) sampling adds the Poisson spacing s = 1 / (2 sqrt(rho)).
    d, n = 0.05, 100_000
    gt, _ = sample_surface(*cube, n, seed=0)
    pred, _ = sample_surface(cube[0] + [d, 0, 0], cube[1], n, seed=1)
    s = 0.5 / math.sqrt(n / 6.0)
    out = chamfer_l1(pred, gt)
    assert out["chamfer_l1"] == pytest.approx(d / 3 + 4 / 6 * (1 - d) * s, abs=2e-4)
    assert out["accuracy"] == pytest.approx(out["completeness"], abs=3e-4)


def test_chamfer_rejects_empty_or_nan():
    with pytest.raises(ValueError, match="points_pred"):
        chamfer_l1(np.zeros((0, 3)), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="non-finite"):
        chamfer_l1(np.full((2, 3), np.nan), np.zeros((4, 3)))


def test_normal_consistency_known_answers(sphere):
    p, n = sample_surface(*sphere, 5000, seed=0)
    assert normal_consistency(p, n, p, n) == pytest.approx(1.0, abs=1e-12)
    assert normal_consistency(p, -n, p, n) == pytest.approx(1.0, abs=1e-12)  # orientation-blind
    ex = np.tile([1.0, 0.0, 0.0], (len(p), 1))
    ey = np.tile([0.0, 3.0, 0.0], (len(p), 1))  # not unit: normalised inside
    assert normal_consistency(p, ey, p, ex) == pytest.approx(0.0, abs=1e-12)
    # 45 degrees everywhere -> cos 45.
    e45 = np.tile([1.0, 1.0, 0.0], (len(p), 1))
    assert normal_consistency(p, e45, p, ex) == pytest.approx(math.sqrt(0.5), abs=1e-12)


def test_point_metrics_is_chamfer_plus_normal_consistency(sphere, cube):
    p, n = sample_surface(*sphere, 3000, seed=0)
    q, m = sample_surface(0.9 * sphere[0], sphere[1], 2000, seed=1)
    both = point_metrics(q, m, p, n)
    assert both == {**chamfer_l1(q, p), "normal_consistency": normal_consistency(q, m, p, n)}
    with pytest.raises(ValueError, match="normals_gt: shape"):
        point_metrics(q, m, p, n[:10])


# --- inside test and IoU --------------------------------------------------------------------------------


def test_volumetric_iou_counts():
    a = np.array([1, 1, 0, 0], bool)
    b = np.array([1, 0, 1, 0], bool)
    assert volumetric_iou(a, b) == pytest.approx(1 / 3)
    assert volumetric_iou(a, a) == 1.0
    assert volumetric_iou(a, ~a) == 0.0
    assert volumetric_iou(np.zeros(3, bool), np.zeros(3, bool)) == 1.0
    with pytest.raises(ValueError, match="shapes differ"):
        volumetric_iou(a, b[:3])


def test_inside_sphere_matches_analytic_answer(sphere):
    pts = np.random.default_rng(0).uniform(-0.55, 0.55, (20_000, 3))
    r = np.linalg.norm(pts, axis=1)
    inside = inside_mesh(*sphere, pts)
    # The icosphere's vertices lie on the sphere and its faces at most ~1e-3 inside it.
    clear = (r < 0.4 - 2e-3) | (r > 0.4)
    np.testing.assert_array_equal(inside[clear], r[clear] < 0.4)
    assert inside.mean() == pytest.approx((4 / 3) * math.pi * 0.4**3 / 1.1**3, abs=0.01)


def test_inside_torus_matches_analytic_answer():
    big, small = 0.3, 0.1
    m = trimesh.creation.torus(big, small, major_sections=96, minor_sections=48)
    pts = np.random.default_rng(1).uniform(-0.45, 0.45, (20_000, 3))
    rho = np.hypot(np.hypot(pts[:, 0], pts[:, 1]) - big, pts[:, 2])  # distance to the core circle
    inside = inside_mesh(m.vertices, m.faces, pts)
    clear = np.abs(rho - small) > 3e-3  # beyond the polygonal approximation error
    np.testing.assert_array_equal(inside[clear], rho[clear] < small)
    assert inside[np.hypot(pts[:, 0], pts[:, 1]) < big - small].sum() == 0  # the hole is outside


def test_fast_winding_number_agrees_with_the_exact_sum():
    m = trimesh.creation.torus(0.3, 0.1, major_sections=48, minor_sections=24)
    pts = np.random.default_rng(2).uniform(-0.45, 0.45, (1500, 3))
    fast = winding_number(m.vertices, m.faces, pts, exact=False)
    exact = winding_number(m.vertices, m.faces, pts, exact=True)
    np.testing.assert_allclose(exact, np.round(exact), atol=1e-9)  # a closed mesh: integers
    assert np.abs(fast - exact).max() < 0.05
    np.testing.assert_array_equal(fast > 0.5, exact > 0.5)


def test_winding_number_orientation_and_holes(sphere):
    v, f = sphere
    pts = np.array([[0.0, 0.0, 0.0], [0.1, -0.2, 0.05], [0.6, 0.0, 0.0]])
    np.testing.assert_allclose(winding_number(v, f[:, ::-1], pts), [-1, -1, 0], atol=0.05)
    # Drop 10 faces: the inside test still holds (a parity test would not notice a hole either way,
    # but a winding number degrades gracefully instead of flipping).
    holed = inside_mesh(v, f[10:], pts)
    np.testing.assert_array_equal(holed, [True, True, False])


def test_inside_test_on_the_figure_is_exact_away_from_the_surface():
    # Evaluation labels predictions with the same inside test preprocessing labels ground truth with.
    from pipeline.shapes.figure import built_in_pose_pair

    _, vb, f = built_in_pose_pair()
    rng = np.random.default_rng(4)
    surf, _ = sample_surface(vb, f, 5000, seed=0)
    pts = np.concatenate([rng.uniform(-0.55, 0.55, (15_000, 3)), surf + rng.normal(0, 0.01, surf.shape)])
    fast = winding_number(vb, f, pts, exact=False)
    exact = winding_number(vb, f, pts, exact=True)
    assert np.abs(fast - exact).max() < 0.06
    np.testing.assert_array_equal(fast > 0.5, exact > 0.5)


def test_nested_spheres_have_analytic_iou():
    r1, r2 = 0.25, 0.4
    s1 = trimesh.creation.icosphere(subdivisions=4, radius=r1)
    s2 = trimesh.creation.icosphere(subdivisions=4, radius=r2)
    pts = np.random.default_rng(3).uniform(-0.55, 0.55, (100_000, 3))
    occ1 = inside_mesh(s1.vertices, s1.faces, pts)
    occ2 = inside_mesh(s2.vertices, s2.faces, pts)
    iou = volumetric_iou(occ1, occ2)
    # Monte Carlo: about 4,200 points inside the small sphere, so a standard error of ~0.004.
    assert iou == pytest.approx((r1 / r2) ** 3, abs=0.015)
    # And the same meshes' polyhedral volumes give the ratio to within the sampling error too.
    assert iou == pytest.approx(s1.volume / s2.volume, abs=0.015)


# --- evaluate_mesh, worst cases, tables -------------------------------------------------------------


@pytest.fixture(scope="module")
def sphere_gt(sphere):
    v, f = sphere
    gt_p, gt_n = sample_surface(v, f, 20_000, seed=11)
    occ_p = np.random.default_rng(5).uniform(-0.55, 0.55, (20_000, 3))
    return gt_p, gt_n, occ_p, inside_mesh(v, f, occ_p)


def test_evaluate_identical_mesh_scores_perfectly(sphere, sphere_gt):
    s = evaluate_mesh(*sphere, *sphere_gt, n_points=20_000, seed=0)
    assert not s.failed and s.reason == ""
    # Only the sampling term of two independent 20k samples (see the Poisson spacing test).
    assert s.chamfer_l1 == pytest.approx(0.5 / math.sqrt(20_000 / trimesh.Trimesh(*sphere).area), rel=0.02)
    assert s.chamfer_l1_x10 == pytest.approx(10 * s.chamfer_l1)
    assert s.normal_consistency > 0.99
    assert s.iou == 1.0


def test_evaluate_shrunk_sphere_matches_analytic_iou(sphere, sphere_gt):
    v, f = sphere
    s = evaluate_mesh(0.8 * v, f, *sphere_gt, n_points=20_000)
    assert s.iou == pytest.approx(0.8**3, abs=0.02)
    # Every predicted point is 0.08 inside (accuracy), every gt point 0.08 outside (completeness).
    assert s.chamfer_l1 == pytest.approx(0.2 * 0.4, abs=0.005)
    assert s.normal_consistency > 0.99


@pytest.mark.parametrize(
    "vertices,faces,reason",
    [
        (None, None, "no mesh"),
        (np.zeros((0, 3)), np.zeros((0, 3), int), "no vertices"),
        (np.eye(3), np.zeros((0, 3), int), "no faces"),
        (np.array([[0, 0, 0], [1, 0, 0], [np.nan, 1, 0]]), np.array([[0, 1, 2]]), "non-finite"),
        (np.eye(3), np.array([[0, 1, 5]]), "out of range"),
        (np.zeros((3, 3)), np.array([[0, 1, 2]]), "zero surface area"),
    ],
)
def test_failed_predictions_get_worst_case_scores(sphere_gt, vertices, faces, reason):
    s = evaluate_mesh(vertices, faces, *sphere_gt, n_points=1000)
    assert s.failed and reason in s.reason
    assert s.chamfer_l1 == pytest.approx(math.sqrt(3) * 1.1)
    assert s.chamfer_l1_x10 == pytest.approx(10 * math.sqrt(3) * 1.1)
    assert s.normal_consistency == 0.0 and s.iou == 0.0
    assert evaluate_mesh(vertices, faces, *sphere_gt, padding=0.0).chamfer_l1 == pytest.approx(math.sqrt(3))


def test_a_real_prediction_never_scores_worse_than_a_failed_one(sphere, sphere_gt):
    v, f = sphere
    far = evaluate_mesh(v + 100.0, f, *sphere_gt, n_points=1000)
    assert not far.failed
    assert far.chamfer_l1 <= worst_chamfer_l1() and far.iou == 0.0


def test_summarise_and_markdown_table():
    scores = [
        MeshScores(0.01, 0.1, 0.9, 0.8, False),
        MeshScores(0.03, 0.3, 0.7, 0.6, False),
        MeshScores.worst("no mesh"),
    ]
    s = summarise(scores)
    w = worst_chamfer_l1()
    assert s["n"] == 3 and s["n_failed"] == 1
    assert s["chamfer_l1"] == pytest.approx((0.04 + w) / 3)
    assert s["chamfer_l1_x10"] == pytest.approx(10 * s["chamfer_l1"])
    assert s["iou"] == pytest.approx(1.4 / 3)
    assert s["normal_consistency"] == pytest.approx(1.6 / 3)
    assert summarise([])["n"] == 0

    table = markdown_table({"ours": s, "ShapeFlow (paper)": PAPER_TABLE1["ShapeFlow"]})
    lines = table.strip().split("\n")
    assert len(lines) == 4
    assert lines[0].startswith("| Method | Chamfer-L1 x10 (paper scale) |")
    assert lines[2].endswith("| 3 | 1 |")
    assert "| ShapeFlow (paper) | 0.1378 | - | 0.5730 | 0.7908 | - | - |" == lines[3]
