"""Frames of a catalog: the transform is exact both ways, every shape fits the unit cube, `catalog` keeps
relative sizes, `area` gives one body in two poses one scale, and inconsistent orientations are named."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.normalisation import Frame, bbox_frame, catalog_frames, survey_mesh
from pipeline.shapes.figure import POSE_A, POSE_B, make_figure, pose_figure
from pipeline.shapes.procedural import generate_shape


def _chair(index: int, scale: float = 1.0, rotvec_deg=(0, 0, 0)):
    raw = generate_shape("chair", index)
    turn = Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()
    return raw.vertices @ turn.T * scale + np.array([3.0, -1.0, 2.0]), raw.faces


def test_a_frame_maps_to_the_unit_cube_and_back_exactly():
    v, _ = _chair(0, 2.5, (0, 30, 0))
    frame = bbox_frame(v, Rotation.from_rotvec([0.1, 0.7, -0.2]).as_matrix())
    n = frame.apply(v)
    assert np.abs(n).max() == pytest.approx(0.5)
    m = np.asarray(frame.to_original())
    np.testing.assert_allclose(n @ m[:3, :3].T + m[:3, 3], v, atol=1e-12)
    assert Frame.from_dict(frame.to_dict()).key() == frame.key()


def test_scale_modes():
    shapes = {"small": _chair(1, 1.0), "large": _chair(2, 2.0), "other": _chair(3, 1.5)}
    surveys = {sid: survey_mesh(v, f) for sid, (v, f) in shapes.items()}
    for mode in ("bbox", "catalog", "area"):
        frames = catalog_frames(surveys, mode).frames
        extents = {sid: np.abs(frames[sid].apply(v)).max() for sid, (v, _) in shapes.items()}
        assert max(extents.values()) <= 0.5 + 1e-9  # every shape fits the unit cube
        if mode == "bbox":
            assert all(e == pytest.approx(0.5) for e in extents.values())
    catalog = catalog_frames(surveys, "catalog").frames
    assert len({f.scale for f in catalog.values()}) == 1  # one scale: relative sizes kept
    area = catalog_frames(surveys, "area").frames
    for sid, (v, f) in shapes.items():  # every shape the same surface area
        assert survey_mesh(area[sid].apply(v), f).area == pytest.approx(
            survey_mesh(area["small"].apply(shapes["small"][0]), shapes["small"][1]).area, rel=1e-9
        )


def test_area_scale_is_pose_robust_where_the_bounding_box_is_not():
    fig = make_figure(2000)
    crouch = {
        "hip_l": (-1.2, 0.0, 0.0),
        "hip_r": (-1.2, 0.0, 0.0),
        "knee_l": (1.6, 0.0, 0.0),
        "knee_r": (1.6, 0.0, 0.0),
    }
    poses = {"down": pose_figure(fig, POSE_A), "raised": pose_figure(fig, {**POSE_B, **crouch})}
    surveys = {sid: survey_mesh(v, fig.faces) for sid, v in poses.items()}
    bbox = catalog_frames(surveys, "bbox").frames
    area = catalog_frames(surveys, "area").frames
    assert abs(bbox["raised"].scale / bbox["down"].scale - 1) > 0.1
    assert abs(area["raised"].scale / area["down"].scale - 1) < 0.01  # skinning changes the area a little


def test_the_common_scale_is_rounded_so_that_a_similar_shape_changes_no_frame():
    shapes = {f"c{k}": _chair(k) for k in range(3)}
    surveys = {sid: survey_mesh(v, f) for sid, (v, f) in shapes.items()}
    before = catalog_frames(surveys, "catalog").frames
    v, f = _chair(1, 0.97)
    after = catalog_frames({**surveys, "new": survey_mesh(v, f)}, "catalog").frames
    assert all(after[sid].key() == before[sid].key() for sid in before)


def test_inconsistent_orientations_are_named_with_alignment_off_and_undone_with_it_on():
    shapes = {f"chair_{k}": _chair(k) for k in range(6)}
    shapes["chair_2"] = _chair(2, 1.0, (90, 0, 0))  # z-up
    surveys = {sid: survey_mesh(v, f) for sid, (v, f) in shapes.items()}
    off = catalog_frames(surveys, align=False)
    assert list(off.turned) == ["chair_2"] and "chair_2 (" in off.warning() and "align: true" in off.warning()
    assert all(np.array_equal(f.rotation, np.eye(3)) for f in off.frames.values())
    on = catalog_frames(surveys, align=True)
    assert on.warning() == "" and list(on.turned) == ["chair_2"]
    undo = on.frames["chair_2"].rotation @ Rotation.from_rotvec(np.radians([90, 0, 0])).as_matrix()
    assert np.degrees(np.linalg.norm(Rotation.from_matrix(undo).as_rotvec())) < 10
