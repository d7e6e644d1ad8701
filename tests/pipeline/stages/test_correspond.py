"""The correspond stage: maps in canonical space, label transfer, the SMS; one corrupt shape fails alone."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline import store
from pipeline.records import ModelManifest
from pipeline.stages import correspond
from pipeline.stages.base import run_items

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def _shape(points: np.ndarray, labels: np.ndarray, shift: float = 0.0) -> correspond.CanonicalShape:
    faces = np.array([[0, 1, 2]] * 0, dtype=np.int64).reshape(0, 3)
    return correspond.CanonicalShape(
        vertices=points, faces=faces, vertex_labels=labels, vertices_canonical=points + shift,
        surface_points=points, surface_normals=np.zeros_like(points), surface_labels=labels,
        surface_canonical=points + shift,
    )  # fmt: skip


def test_a_shape_maps_onto_itself_and_labels_travel_along_the_map():
    rng = np.random.default_rng(0)
    points = rng.uniform(-0.5, 0.5, (200, 3))
    labels = (points[:, 1] > 0).astype(np.int32)
    shape, template = _shape(points, labels), _shape(points[::-1].copy(), labels[::-1].copy())
    arrays, agreement = correspond.correspond_shape(shape, {"t": template}, "s")
    np.testing.assert_array_equal(points[::-1][arrays["t__vertex_index"]], points)
    assert arrays["t__sample_distance"].max() == 0 and agreement == {"t": 1.0}
    np.testing.assert_array_equal(arrays["t__sample_labels"], labels)
    sms = correspond.sms_scores({"a": shape, "b": _shape(points, labels, 0.01)}, correspond.CorrespondConfig())
    assert sms["canonical"]["mean"] == pytest.approx(1.0) and sms["canonical"]["n"] == 1


def test_vertex_labels_take_the_majority_of_their_faces():
    faces = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 1]])
    labels = correspond.vertex_labels_from_faces(faces, np.array([1, 1, -1]), 5)
    np.testing.assert_array_equal(labels, [1, 1, 1, 1, -1])


def test_one_corrupt_shape_fails_alone(copy_space):
    catalog = copy_space
    model = ModelManifest.current(catalog.store_path, "tiny")
    items, context = correspond.plan(catalog, model)
    bad = next(item.id for item in items if item.id not in context.templates)
    arrays, attrs = store.read_record(catalog.store_path, "canonical", bad)
    arrays["vertices_canonical"][3] = np.nan  # a diverged deformation
    store.write_record(catalog.store_path, "canonical", bad, arrays, attrs)
    run = run_items(correspond.SHAPES, catalog.store_path, items, context)
    assert sorted(run.ready) == sorted(item.id for item in items if item.id != bad)
    (failure,) = run.failures
    assert failure.shape_id == bad and failure.stage == "correspond" and "non-finite" in failure.reason
    maps, attrs = store.read_record(catalog.store_path, "correspondence", run.ready[0])
    assert attrs["templates"] == list(context.templates)
    assert len(maps) == 9 * len(context.templates)  # vertices, samples, input vertices: index, distance, labels
