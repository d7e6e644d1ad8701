"""The whole preprocess stage on one shape (pipeline/stages/preprocess.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from pipeline import geometry as geo
from pipeline.errors import ConfigError, InvalidMeshError
from pipeline.mesh_io import RawShape
from pipeline.shapes.procedural import LABEL_NAMES, generate_shape
from pipeline.stages.preprocess import PRESETS, PreprocessConfig, ProcessedShape, preprocess_shape


@pytest.fixture(scope="module")
def chair() -> tuple[RawShape, ProcessedShape]:
    raw = generate_shape("chair", 0, seed=0)
    return raw, preprocess_shape(raw, PreprocessConfig())


def test_arrays_have_the_promised_shapes_and_dtypes(chair):
    _, p = chair
    cfg = PreprocessConfig()
    n_v, n_f = len(p.vertices), len(p.faces)
    expected = {
        "vertices": ((n_v, 3), np.float32),
        "faces": ((n_f, 3), np.int32),
        "face_labels": ((n_f,), np.int32),
        "surface_points": ((cfg.n_surface, 3), np.float32),
        "surface_normals": ((cfg.n_surface, 3), np.float32),
        "surface_labels": ((cfg.n_surface,), np.int32),
        "occupancy_points": ((cfg.n_occupancy, 3), np.float32),
        "occupancy": ((cfg.n_occupancy,), np.bool_),
        "center": ((3,), np.float64),
    }
    for name, (shape, dtype) in expected.items():
        arr = getattr(p, name)
        assert arr.shape == shape and arr.dtype == dtype, name
    assert isinstance(p.scale, float)
    json.dumps(p.stats)


def test_simplified_mesh_is_watertight_normalised_and_labelled(chair):
    raw, p = chair
    assert p.stats["simplified"] and p.stats["simplified_faces"] < p.stats["repaired_faces"]
    assert len(p.faces) >= PreprocessConfig().min_faces * 0.9
    t = geo.mesh_topology(p.faces)
    assert t.closed_manifold and t.n_components == 1
    assert t.genus == raw.metadata["genus"]
    assert np.isclose(np.abs(p.vertices).max(), 0.5, atol=2e-3)
    # The transform maps the raw mesh into the unit cube.
    nv = (raw.vertices - p.center) * p.scale
    np.testing.assert_allclose(nv.max(axis=0) - nv.min(axis=0), np.ptp(nv, axis=0))
    assert np.ptp(nv, axis=0).max() == pytest.approx(1.0)
    np.testing.assert_allclose((nv.max(axis=0) + nv.min(axis=0)) / 2, 0.0, atol=1e-12)
    n_labels = len(LABEL_NAMES["chair"])
    assert p.face_labels.min() >= 0 and p.face_labels.max() < n_labels
    assert set(np.unique(p.face_labels)) == set(np.unique(raw.face_labels))


def test_surface_samples_on_the_simplified_mesh(chair):
    _, p = chair
    dist, idx = geo.closest_faces(p.vertices.astype(np.float64), p.faces, p.surface_points.astype(np.float64))
    assert dist.max() < 1e-5
    np.testing.assert_allclose(np.linalg.norm(p.surface_normals, axis=1), 1.0, atol=1e-5)
    # Sample labels are those of their faces (up to samples on an edge between two parts).
    assert np.mean(p.surface_labels == p.face_labels[idx]) > 0.995
    assert set(np.unique(p.surface_labels)) == set(np.unique(p.face_labels))


def test_occupancy_fraction_matches_mesh_volume(chair):
    _, p = chair
    n_u = p.stats["n_occupancy_uniform"]
    assert n_u == PreprocessConfig().n_occupancy // 2
    uniform = p.occupancy_points[:n_u]
    assert np.abs(uniform).max() <= 0.55 + 1e-6
    volume = geo.mesh_volume(p.vertices.astype(np.float64), p.faces)
    estimate = p.occupancy[:n_u].mean() * 1.1**3
    assert estimate == pytest.approx(volume, rel=0.05)
    assert p.occupancy[n_u:].mean() > 0.2  # near-surface points fall on both sides


def test_preprocess_is_deterministic_for_the_seed(chair):
    raw, p = chair
    cfg = PRESETS["quick"]
    a, b = preprocess_shape(raw, cfg), preprocess_shape(raw, cfg)
    for name in ("vertices", "faces", "surface_points", "occupancy_points", "occupancy"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    c = preprocess_shape(raw, PreprocessConfig(n_surface=2048, n_occupancy=8192, seed=1))
    assert not np.array_equal(a.surface_points, c.surface_points)
    np.testing.assert_array_equal(a.faces, c.faces)


def test_face_budget_wins_over_ratio_and_min_faces_is_a_floor(chair):
    raw, _ = chair
    base = dict(n_surface=256, n_occupancy=1024)
    p = preprocess_shape(raw, PreprocessConfig(target_faces=1200, **base))
    assert abs(p.stats["simplified_faces"] - 1200) < 50
    p = preprocess_shape(raw, PreprocessConfig(simplify_ratio=0.01, min_faces=800, **base))
    assert p.stats["simplified_faces"] >= 780
    p = preprocess_shape(raw, PreprocessConfig(simplify_ratio=1.0, **base))
    assert not p.stats["simplified"] and p.stats["simplified_faces"] == p.stats["repaired_faces"]


def test_unwatertight_soup_is_repaired_end_to_end():
    m = trimesh.creation.box(extents=(1.0, 2.0, 3.0)).subdivide().subdivide()
    v = m.vertices[m.faces].reshape(-1, 3)  # unmerged soup
    f = np.arange(len(v)).reshape(-1, 3)[10:]  # with a hole
    raw = RawShape("soup.stl", v, f, None, {})
    p = preprocess_shape(raw, PreprocessConfig(n_surface=512, n_occupancy=20000))
    assert p.stats["repair_method"] == "pymeshlab"
    assert geo.mesh_topology(p.faces).closed_manifold
    assert np.all(p.face_labels == -1) and np.all(p.surface_labels == -1)
    assert p.scale == pytest.approx(1 / 3)
    assert geo.mesh_volume(p.vertices.astype(np.float64), p.faces) == pytest.approx(6.0 / 27, rel=0.01)


@pytest.mark.parametrize(
    "vertices, faces, words",
    [
        (np.array([[0, 0, 0], [np.nan, 0, 0], [0, 1, 0]]), np.array([[0, 1, 2]]), "non-finite"),
        (np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), "no usable vertices"),
        (np.eye(3), np.array([[0, 1, 7]]), "out of range"),
    ],
)
def test_bad_raw_shapes_raise_naming_the_source(vertices, faces, words):
    with pytest.raises(InvalidMeshError, match=words) as info:
        preprocess_shape(RawShape("bad/shape.obj", vertices, faces, None, {}), PRESETS["quick"])
    assert info.value.source == "bad/shape.obj"


def test_too_many_faces_is_refused():
    raw = generate_shape("table", 0, 0)
    with pytest.raises(InvalidMeshError, match="too large"):
        preprocess_shape(raw, PreprocessConfig(max_input_faces=100))


def test_config_from_dict_fingerprint_and_presets():
    cfg = PreprocessConfig.from_dict({"simplify_ratio": 0.2, "n_surface": 1000})
    assert cfg.simplify_ratio == 0.2 and cfg.n_surface == 1000
    with pytest.raises(ConfigError, match="n_surfaces") as info:
        PreprocessConfig.from_dict({"n_surfaces": 10})
    assert "n_surface" in str(info.value) and "simplify_ratio" in str(info.value)
    with pytest.raises(ConfigError, match="simplify_ratio"):
        PreprocessConfig(simplify_ratio=0.0)
    assert PreprocessConfig().fingerprint() == PreprocessConfig().fingerprint()
    assert PreprocessConfig().fingerprint() != PreprocessConfig(seed=1).fingerprint()
    assert PreprocessConfig.from_dict(cfg.to_dict()) == cfg
    assert PreprocessConfig.preset("paper") == PreprocessConfig()
    # Whole numbers from YAML are the same config as floats; wrong types are catalog errors.
    assert PreprocessConfig.from_dict({"padding": 0}).fingerprint() == PreprocessConfig(padding=0.0).fingerprint()
    with pytest.raises(ConfigError, match="n_surface must be an integer"):
        PreprocessConfig.from_dict({"n_surface": "many"})
    with pytest.raises(ConfigError, match="union_overlaps"):
        PreprocessConfig.from_dict({"union_overlaps": "yes"})
    with pytest.raises(ConfigError, match="quick"):
        PreprocessConfig.preset("nope")


# ---------------------------------------------------------------------------------------------------
# The stage over a catalog, in this process (no Prefect)


def test_stage_runs_in_memory_caches_by_content_and_isolates_a_bad_file(tmp_path):
    from flows.registry import load_catalog
    from pipeline import store
    from pipeline.stages import preprocess
    from tests.flows.catalogs import write_folder_catalog

    catalog_file, folder = write_folder_catalog(tmp_path, 2)
    (folder / "broken.obj").write_text("v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n")
    catalog = load_catalog(catalog_file, "chairs")
    store.init_store(catalog.store_path)
    run, summary = preprocess.run_in_memory(catalog)
    assert sorted(run.ready) == ["chair0", "chair1"] and not summary["gone"]
    (failure,) = run.failures
    assert failure.shape_id == "broken" and "non-finite" in failure.reason and failure.source.endswith("broken.obj")
    assert failure.stage == "preprocess"  # its survey found it: one failure, filed under the stage
    again, summary = preprocess.run_in_memory(catalog)
    assert not again.todo and again.counts()["skipped"] == 3  # the known failure is not retried either
    assert summary["listed"] == 3 and [f["shape_id"] for f in summary["failed"]] == ["broken"]
