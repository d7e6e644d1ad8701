"""The built-in articulated figure: closed manifold, shared connectivity, sane skinning, a loss of volume
under linear interpolation (what makes the pose experiment meaningful), and the pose-pair loader."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from pipeline.errors import InvalidMeshError
from pipeline.geometry import sample_surface, winding_number
from pipeline.shapes.figure import (
    JOINTS,
    POSE_A,
    POSE_B,
    bone_transforms,
    built_in_pose_pair,
    load_pose_pair,
    load_pose_sequence,
    make_figure,
    pose_figure,
)
from shapeflow_model import enclosed_volume


@pytest.fixture(scope="module")
def fig():
    return make_figure()


@pytest.fixture(scope="module")
def pair():
    return built_in_pose_pair()


def _closed_manifold(v, f) -> bool:
    m = trimesh.Trimesh(v, f, process=False)
    return bool(m.is_watertight and m.is_winding_consistent and enclosed_volume(v, f) > 0)


def test_rest_figure_is_a_closed_manifold_near_the_face_budget(fig):
    assert _closed_manifold(fig.rest_vertices, fig.faces)
    assert abs(len(fig.faces) - 4000) < 0.15 * 4000
    assert trimesh.Trimesh(fig.rest_vertices, fig.faces, process=False).euler_number == 2  # genus 0
    small = make_figure(n_faces_target=1500, seed=3)  # other proportions, other budget
    assert _closed_manifold(small.rest_vertices, small.faces)
    assert abs(len(small.faces) - 1500) < 0.15 * 1500


def test_skinning_weights_are_a_partition_of_unity(fig):
    w = fig.weights
    assert w.shape == (len(fig.rest_vertices), len(fig.skeleton.bones))
    assert (w >= 0).all()
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
    # Every bone owns part of the body, and blending happens (weights strictly between 0 and 1).
    assert (w.max(axis=0) > 0.99).all()
    assert ((w.max(axis=1) < 0.9).mean()) > 0.05


def test_rest_pose_and_rigid_root_rotation_are_exact(fig):
    np.testing.assert_allclose(pose_figure(fig, {}), fig.rest_vertices, atol=1e-12)
    rv = np.array([0.3, -1.1, 0.4])
    rotated = pose_figure(fig, {"root": rv})
    expected = fig.rest_vertices @ Rotation.from_rotvec(rv).as_matrix().T  # the root joint is the origin
    np.testing.assert_allclose(rotated, expected, atol=1e-12)


def test_a_child_follows_its_parent_and_other_limbs_stay(fig):
    sk = fig.skeleton
    rot, trans = bone_transforms(sk, {"shoulder_l": (0.0, 0.0, 1.0)})
    b_fore = sk.bones.index("forearm_l")
    b_upper = sk.bones.index("upper_arm_l")
    elbow = sk.heads[b_fore]
    # The elbow is carried by the upper arm: both bones map it to the same place.
    np.testing.assert_allclose(rot[b_fore] @ elbow + trans[b_fore], rot[b_upper] @ elbow + trans[b_upper])
    posed = pose_figure(fig, {"shoulder_l": (0.0, 0.0, 1.0)})
    arm = fig.weights[:, [b_upper, b_fore]].sum(axis=1)
    np.testing.assert_allclose(posed[arm == 0], fig.rest_vertices[arm == 0], atol=1e-12)
    assert np.abs(posed[arm > 0.99] - fig.rest_vertices[arm > 0.99]).max() > 0.1


def test_pose_rejects_unknown_joints(fig):
    with pytest.raises(ValueError, match="valid joints: root, neck, shoulder_l"):
        pose_figure(fig, {"wrist_l": (0, 0, 1)})
    with pytest.raises(ValueError, match="rotation vector"):
        pose_figure(fig, {"knee_l": (0, 1)})


def test_built_in_pair_shares_faces_and_is_deterministic(pair, fig):
    va, vb, f = pair
    assert va.shape == vb.shape == fig.rest_vertices.shape
    np.testing.assert_array_equal(f, fig.faces)
    assert _closed_manifold(va, f) and _closed_manifold(vb, f)
    assert np.abs(va - vb).max() > 0.2  # large motion, not a perturbation
    assert np.abs(np.concatenate([va, vb])).max() <= 0.45 + 1e-12  # inside the unit cube
    va2, vb2, f2 = built_in_pose_pair()
    np.testing.assert_array_equal(va, va2)
    np.testing.assert_array_equal(vb, vb2)
    np.testing.assert_array_equal(f, f2)


def test_skinned_poses_keep_volume_within_a_few_percent(fig):
    v0 = enclosed_volume(fig.rest_vertices, fig.faces)
    for pose in (POSE_A, POSE_B):
        ratio = enclosed_volume(pose_figure(fig, pose), fig.faces) / v0
        assert ratio == pytest.approx(1.0, abs=0.03)


@pytest.mark.parametrize("which", ["a", "b"])
def test_posed_limbs_do_not_pass_through_the_body(pair, which):
    # Points just outside the surface must be outside the solid; an arm or leg sunk into the torso would
    # put many of them inside.
    va, vb, f = pair
    v = va if which == "a" else vb
    s = sample_surface(v, f, 10_000, 0)
    p, n = s.points, s.normals
    assert (winding_number(v, f, p + 0.003 * n) > 0.5).mean() < 0.002
    assert (winding_number(v, f, p - 0.003 * n) < 0.5).mean() < 0.002


def test_linear_interpolation_loses_volume(pair):
    va, vb, f = pair
    t = np.linspace(0.0, 1.0, 11)
    frames = (1 - t)[:, None, None] * va + t[:, None, None] * vb
    ratio = enclosed_volume(frames, f) / enclosed_volume(va, f)
    print(f"linear interpolation volume ratio: midpoint {ratio[5]:.4f}, min {ratio.min():.4f}")
    # A rotating limb shortens along the chord (the paper's human: min 0.776).
    assert ratio[5] < 0.95
    assert ratio.min() < 0.95 and ratio.max() <= 1.0 + 1e-9


def test_loader_round_trip_keeps_vertex_order(pair, tmp_path):
    va, vb, f = pair
    paths = []
    for name, v in (("a.ply", va), ("b.ply", vb), ("c.obj", 0.5 * (va + vb))):
        trimesh.Trimesh(v, f, process=False).export(tmp_path / name)
        paths.append(tmp_path / name)
    la, lb, lf = load_pose_pair(paths[0], paths[1])
    np.testing.assert_array_equal(lf, f)
    np.testing.assert_allclose(la, va, atol=1e-6)
    np.testing.assert_allclose(lb, vb, atol=1e-6)
    frames, lf3 = load_pose_sequence(paths)
    assert frames.shape == (3, *va.shape)
    np.testing.assert_allclose(frames[2], 0.5 * (va + vb), atol=1e-6)


def test_loader_refuses_different_connectivity(pair, tmp_path):
    va, vb, f = pair
    a, b, c = tmp_path / "a.ply", tmp_path / "rolled.ply", tmp_path / "sphere.ply"
    trimesh.Trimesh(va, f, process=False).export(a)
    # The same triangles with their corners listed in another order still break per-index correspondence
    # checks downstream: refused.
    trimesh.Trimesh(vb, np.roll(f, 1, axis=1), process=False).export(b)
    trimesh.creation.icosphere(subdivisions=2).export(c)
    with pytest.raises(InvalidMeshError, match=r"rolled\.ply \(vs .*a\.ply\).*faces differ"):
        load_pose_pair(a, b)
    with pytest.raises(InvalidMeshError, match=r"sphere\.ply \(vs .*a\.ply\).*vertices"):
        load_pose_pair(a, c)
    with pytest.raises(InvalidMeshError, match=r"missing\.ply: file not found"):
        load_pose_pair(a, tmp_path / "missing.ply")
    (tmp_path / "junk.ply").write_text("not a mesh")
    with pytest.raises(InvalidMeshError, match=r"junk\.ply"):
        load_pose_pair(tmp_path / "junk.ply", a)


def test_joint_names_are_the_pose_keys(fig):
    assert fig.skeleton.joints == JOINTS
    assert set(POSE_A) <= set(JOINTS) and set(POSE_B) <= set(JOINTS)
