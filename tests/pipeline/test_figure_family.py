"""The figure family (catalog `demo_figures`): one connectivity, closed meshes, every body part, proportions
that keep the joints together, deterministic members, some turned about the vertical."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from pipeline.shapes.figure import PART_NAMES, pose_figure
from pipeline.shapes.figure_family import FAMILY_FACES, figure_member, make_figure, reshape_figure
from pipeline.shapes.procedural import LABEL_NAMES, generate_shape


@pytest.fixture(scope="module")
def members():
    return [figure_member(k) for k in range(8)]


def test_members_share_one_connectivity_and_are_closed(members):
    faces = members[0].faces
    for m in members:
        np.testing.assert_array_equal(m.faces, faces)
        assert m.vertices.shape == members[0].vertices.shape
        mesh = trimesh.Trimesh(m.vertices, m.faces, process=False)
        assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    # they differ: proportions and poses
    assert min(np.abs(m.vertices - members[0].vertices).max() for m in members[1:]) > 0.05


def test_every_body_part_is_labelled_per_vertex_and_per_face(members):
    m = members[0]
    assert LABEL_NAMES["figure"] == list(PART_NAMES) and len(PART_NAMES) >= 10
    assert set(np.unique(m.parts)) == set(range(len(PART_NAMES)))
    assert set(np.unique(m.face_labels)) == set(range(len(PART_NAMES)))
    raw = generate_shape("figure", 3)
    np.testing.assert_array_equal(raw.faces, m.faces)
    assert raw.face_labels.shape == (len(m.faces),) and raw.metadata["params"]["size"] > 0


def test_members_are_deterministic_and_some_are_turned():
    np.testing.assert_array_equal(figure_member(5).vertices, figure_member(5).vertices)
    assert not np.array_equal(figure_member(5, seed=1).vertices, figure_member(5).vertices)
    turns = [figure_member(k).params["turn_deg"] for k in range(16)]
    assert 0 < sum(t != 0 for t in turns) < 16


def test_reshaping_keeps_the_joints_together_and_unit_factors_change_nothing():
    rest = make_figure(FAMILY_FACES)
    same = reshape_figure(rest, {}, {})
    np.testing.assert_allclose(same.rest_vertices, rest.rest_vertices, atol=1e-12)
    long_arms = reshape_figure(rest, {"upper_arm_l": 1.2, "forearm_l": 1.2}, {"thigh_l": 1.3})
    sk, new = rest.skeleton, long_arms.skeleton
    b_upper, b_fore = sk.bones.index("upper_arm_l"), sk.bones.index("forearm_l")
    # the elbow moved out along the arm by 20% of the upper arm; the forearm hangs on it
    upper = sk.heads[b_fore] - sk.heads[b_upper]
    np.testing.assert_allclose(new.heads[b_fore] - new.heads[b_upper], 1.2 * upper, atol=1e-12)
    right = sk.bones.index("forearm_r")
    np.testing.assert_allclose(new.heads[right], sk.heads[right], atol=1e-12)
    mesh = trimesh.Trimesh(pose_figure(long_arms, {"elbow_l": (0.0, 0.0, 0.5)}), rest.faces, process=False)
    assert mesh.is_watertight and mesh.volume > trimesh.Trimesh(rest.rest_vertices, rest.faces).volume
