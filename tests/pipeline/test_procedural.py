"""The built-in procedural collection: valid closed labelled meshes, deterministic, varied."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline import geometry as geo
from pipeline.errors import CatalogError
from pipeline.shapes.procedural import FAMILIES, GENERATOR_VERSION, LABEL_NAMES, generate_shape


@pytest.fixture(scope="module")
def chairs():
    return [generate_shape("chair", i, seed=0) for i in range(24)]


@pytest.fixture(scope="module")
def tables():
    return [generate_shape("table", i, seed=0) for i in range(24)]


@pytest.mark.parametrize("family", sorted(FAMILIES))
@pytest.mark.parametrize("seed", [0, 1, 7])
def test_generated_meshes_are_closed_labelled_manifolds(family, seed):
    for index in range(8):
        s = generate_shape(family, index, seed)
        assert s.vertices.dtype == np.float64 and s.vertices.shape[1] == 3
        assert s.faces.dtype == np.int64 and s.face_labels.dtype == np.int32
        t = geo.mesh_topology(s.faces)
        assert t.watertight and t.winding_consistent and t.manifold_vertices, s.source
        assert t.n_components == 1, s.source
        assert t.genus == s.metadata["genus"]
        assert geo.mesh_volume(s.vertices, s.faces) > 0
        assert len(s.face_labels) == len(s.faces)
        assert s.face_labels.min() >= 0 and s.face_labels.max() < len(LABEL_NAMES[family])
        assert 500 < len(s.faces) < 20000
        # The floor is y = 0 and nothing is below it.
        assert s.vertices[:, 1].min() == pytest.approx(0.0, abs=1e-6)
        json.dumps(s.metadata)
        assert s.metadata["generator_version"] == GENERATOR_VERSION
        assert s.source == f"procedural:{family}/{index}?seed={seed}"


def test_generation_is_deterministic_and_varies_with_index_and_seed():
    a, b = generate_shape("chair", 3, 5), generate_shape("chair", 3, 5)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)
    np.testing.assert_array_equal(a.face_labels, b.face_labels)
    assert a.metadata == b.metadata
    assert generate_shape("chair", 4, 5).metadata["params"] != a.metadata["params"]
    assert generate_shape("chair", 3, 6).metadata["params"] != a.metadata["params"]


def test_chair_parts_match_their_parameters(chairs):
    names = LABEL_NAMES["chair"]
    for s in chairs:
        present = {names[i] for i in np.unique(s.face_labels)}
        assert {"seat", "back", "leg"} <= present
        assert ("arm" in present) == s.metadata["params"]["has_arms"]
        # Seat faces sit around the seat height, legs reach the floor.
        y = s.vertices[s.faces].mean(axis=1)[:, 1]
        p = s.metadata["params"]
        seat = s.face_labels == names.index("seat")
        assert np.all(np.abs(y[seat] - (p["seat_height"] - p["seat_thickness"] / 2)) < p["seat_thickness"])
        assert y[s.face_labels == names.index("leg")].min() < 0.05


def test_chair_structure_varies(chairs):
    params = [s.metadata["params"] for s in chairs]
    assert {p["leg_style"] for p in params} == {"four", "pedestal"}
    assert {p["back_style"] for p in params} == {"solid", "slatted"}
    assert {p["has_arms"] for p in params} == {True, False}
    genera = {s.metadata["genus"] for s in chairs}
    assert 0 in genera and len(genera) >= 3
    # A slatted back with n slats between posts and rail encloses n + 1 openings; each arm closes
    # a loop seat - post - rest - back.
    for s, p in zip(chairs, params, strict=True):
        if p["has_arms"]:
            assert s.metadata["genus"] >= 2
        if p["back_style"] == "slatted" and not p["has_arms"] and not p.get("stretchers"):
            assert s.metadata["genus"] == p["slat_count"] + 1
        if p["back_style"] == "solid" and not p["has_arms"] and not p.get("stretchers"):
            assert s.metadata["genus"] == 0


def test_table_structure_varies(tables):
    params = [s.metadata["params"] for s in tables]
    assert {p["top_shape"] for p in params} == {"rect", "round"}
    assert {p["leg_style"] for p in params} == {"four", "pedestal"}
    assert len({s.metadata["genus"] for s in tables}) >= 2
    names = LABEL_NAMES["table"]
    for s in tables:
        present = {names[i] for i in np.unique(s.face_labels)}
        assert {"top", "leg"} <= present


def test_unknown_family_lists_valid_ones():
    with pytest.raises(CatalogError, match="chair") as info:
        generate_shape("sofa", 0, 0)
    assert "table" in str(info.value) and "sofa" in str(info.value)
    with pytest.raises(CatalogError):
        generate_shape("chair", -1, 0)
