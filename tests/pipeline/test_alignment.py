"""Rigid pre-alignment: known rotations of a shape are recovered (by Chamfer, and by corresponding points); a mixed
catalog ends in its majority's frame; the figure family's turns are undone."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline import alignment as A
from pipeline.geometry import normalise_to_unit_cube, sample_surface
from pipeline.normalisation import catalog_frames, survey_mesh
from pipeline.shapes.figure_family import figure_member
from pipeline.shapes.procedural import generate_shape


def _points(family: str, index: int, n: int = 2048) -> np.ndarray:
    raw = generate_shape(family, index, seed=0)
    v, _, _ = normalise_to_unit_cube(raw.vertices)
    pts = sample_surface(v, raw.faces, n, index).points
    return pts


def test_cube_rotations_are_the_24_proper_axis_permutations():
    rots = A.cube_rotations()
    assert rots.shape == (24, 3, 3)
    np.testing.assert_array_equal(rots[0], np.eye(3))
    for r in rots:
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(r) == pytest.approx(1.0)  # no mirror among them
    assert len({tuple(r.ravel()) for r in rots}) == 24


def test_kabsch_recovers_an_exact_rotation():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(100, 3))
    r = Rotation.from_rotvec([0.3, -1.1, 0.4]).as_matrix()
    np.testing.assert_allclose(A.kabsch(p, p @ r.T), r, atol=1e-10)
    # a reflection is never returned: the best proper rotation instead
    mirrored = p * np.array([-1.0, 1.0, 1.0])
    assert np.linalg.det(A.kabsch(p, mirrored)) == pytest.approx(1.0)


@pytest.mark.parametrize(
    "rotvec_deg",
    [
        (90, 0, 0),  # z-up chair from a y-up one
        (0, 180, 0),  # facing backwards
        (0, 90, 0),
        (0, 0, -90),
        (0, 180 + 12, 0),  # backwards and 12 degrees off the axes
        (0, 25, 0),  # a turn about the vertical that is no cube rotation
    ],
)
def test_align_to_recovers_known_rotations(rotvec_deg):
    chair = _points("chair", 3)
    turn = Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()
    res = A.align_to(chair @ turn.T, chair)
    # the recovered rotation undoes the turn to within a few degrees (sampling noise of 2048 points)
    assert A.rotation_angle_deg(res.rotation @ turn) < 3.0
    assert res.chamfer_aligned < 0.5 * res.chamfer_as_is


def test_small_tilts_are_not_refined():
    # only the facing (about the up axis) is refined: a tilted shape keeps its tilt rather than being matched
    # to another shape's slope
    chair = _points("chair", 3)
    tilt = Rotation.from_rotvec(np.radians([8, 0, 0])).as_matrix()
    res = A.align_to(chair @ tilt.T, chair)
    assert A.nearest_cube_rotation(res.rotation) == 0
    assert abs(Rotation.from_matrix(res.rotation).as_rotvec()[0]) < 1e-9


def test_align_to_leaves_a_matching_shape_alone():
    a, b = _points("chair", 3, 2048), _points("chair", 3, 1500)  # two samples of the same surface
    res = A.align_to(a, b)
    np.testing.assert_array_equal(res.rotation, np.eye(3))
    assert not res.turned


def test_catalog_alignment_turns_the_minority_into_the_majority_frame():
    turns = {
        "chair_2": Rotation.from_rotvec(np.radians([90, 0, 0])).as_matrix(),  # z-up
        "chair_5": Rotation.from_rotvec(np.radians([0, 180, 0])).as_matrix(),  # facing backwards
    }
    sets = {}
    for k in range(7):
        pts = _points("chair", k)
        sid = f"chair_{k}"
        sets[sid] = pts @ turns[sid].T if sid in turns else pts
    cat = A.align_catalog(sets)
    assert cat.turned() == sorted(turns)
    for sid, turn in turns.items():
        # turned back onto the majority's (the generator's) frame: up and facing restored
        assert A.rotation_angle_deg(cat.shapes[sid].rotation @ turn) < 10.0
    for sid in set(sets) - set(turns):
        np.testing.assert_array_equal(cat.shapes[sid].rotation, np.eye(3))


def test_describe_rotation():
    assert A.describe_rotation(np.eye(3)) == "none"
    assert A.describe_rotation(Rotation.from_rotvec([np.pi / 2, 0, 0]).as_matrix()) == "90 deg about x"
    assert A.describe_rotation(Rotation.from_rotvec([0, -np.pi / 2, 0]).as_matrix()) == "-90 deg about y"


@pytest.mark.parametrize("rotvec_deg", [(0, 180, 0), (0, 37, 0), (0, -120, 0), (90, 0, 0), (0, 180 - 7, 0)])
def test_corresponding_points_recover_any_turn_front_from_back(rotvec_deg):
    # a standing body is near front/back symmetric (the Chamfer distance confuses a 180 degree turn on posed
    # figures); corresponding vertices do not
    body = figure_member(1).vertices
    turn = Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()
    res = A.align_corresponding(body @ turn.T + 0.3, body)
    assert A.rotation_angle_deg(res.rotation @ turn) < 0.5
    np.testing.assert_array_equal(A.align_corresponding(body, body).rotation, np.eye(3))


def test_catalog_frames_undo_the_turns_of_the_figure_family():
    members = {f"f{k}": figure_member(k) for k in range(12)}
    surveys = {sid: survey_mesh(m.vertices, m.faces) for sid, m in members.items()}
    frames = catalog_frames(surveys, align=True)
    assert set(frames.turned) == {sid for sid, m in members.items() if m.params["turn_deg"]}
    for sid, m in members.items():
        true = Rotation.from_euler("y", m.params["turn_deg"], degrees=True).as_matrix()
        if m.params["turn_deg"]:  # back to the generator's frame, within what another pose allows
            assert A.rotation_angle_deg(frames.frames[sid].rotation @ true) < 12.0
        else:
            np.testing.assert_array_equal(frames.frames[sid].rotation, np.eye(3))
