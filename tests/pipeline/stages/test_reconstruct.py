"""The reconstruct stage's input handling and tables (plain functions, no Prefect)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from pipeline.errors import InvalidMeshError
from pipeline.geometry import normalise_to_unit_cube
from pipeline.metrics import MeshScores
from pipeline.readers import read_points
from pipeline.stages.reconstruct import MIN_POINTS, load_point_folder, summary_table


def read_point_cloud(path):
    return read_points(path, MIN_POINTS)


def cloud(n: int = 50, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, size=(n, 3)).astype(np.float32)


def test_point_cloud_formats_read_the_same_points(tmp_path):
    pts = cloud()
    np.save(tmp_path / "a.npy", np.hstack([pts, np.ones((len(pts), 2), np.float32)]))  # extra columns dropped
    np.savetxt(tmp_path / "b.xyz", pts, header="x y z")
    trimesh.PointCloud(pts).export(tmp_path / "c.ply")
    for name in ("a.npy", "b.xyz", "c.ply"):
        np.testing.assert_allclose(read_point_cloud(tmp_path / name), pts, atol=1e-6)


def test_a_bad_file_is_recorded_and_the_others_go_on(tmp_path):
    np.save(tmp_path / "good.npy", cloud())
    (tmp_path / "garbage.ply").write_bytes(b"\x00\xff not a ply \x13" * 20)
    np.save(tmp_path / "nan.npy", np.full((20, 3), np.nan))
    np.savetxt(tmp_path / "few.xyz", cloud(3))
    (tmp_path / "empty.xyz").write_text("")
    (tmp_path / "notes.txt").write_text("not a point cloud: ignored")
    inputs = load_point_folder(tmp_path, normalize=False)
    points, sources, failures = inputs.observations, inputs.sources, inputs.failures
    assert list(points) == ["good"] and sources["good"].endswith("good.npy")
    reasons = {f["observation"]: f["reason"] for f in failures}
    assert set(reasons) == {"garbage", "nan", "few", "empty"}
    assert all(f["file"].startswith(str(tmp_path)) for f in failures)
    assert "NaN" in reasons["nan"] and "3 points" in reasons["few"] and "empty" in reasons["empty"]
    with pytest.raises(InvalidMeshError, match="garbage.ply"):
        read_point_cloud(tmp_path / "garbage.ply")


def test_clashing_stems_keep_their_suffix(tmp_path):
    np.save(tmp_path / "a.npy", cloud(seed=1))
    np.savetxt(tmp_path / "a.xyz", cloud(seed=2))
    inputs = load_point_folder(tmp_path)
    assert sorted(inputs.observations) == ["a_npy", "a_xyz"] and not inputs.failures
    assert set(inputs.transforms) == {"a_npy", "a_xyz"}  # normalised to the unit cube, transform kept


def test_normalisation_fits_the_unit_cube_and_inverts():
    pts = cloud() * np.array([3.0, 1.0, 0.5]) + 7.0
    normed, center, scale = normalise_to_unit_cube(pts)
    assert np.ptp(normed, axis=0).max() == pytest.approx(1.0) and np.abs(normed).max() <= 0.5 + 1e-6
    np.testing.assert_allclose(normed / scale + center, pts, atol=1e-5)


def test_summary_table_counts_failures_at_worst_case():
    good = MeshScores(0.01, 0.1, 0.9, 0.8, False).__dict__
    table = summary_table({"shapeflow": [good, MeshScores.worst("no mesh").__dict__]}, {"shapeflow": 2.5})
    row = next(line for line in table.splitlines() if line.startswith("| ShapeFlow without"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[-2:] == ["2", "1"] and cells[3] == "0.4000" and cells[5] == "2.5000"
    assert "paper Table 1: ShapeFlow" in table


def test_an_earlier_run_is_kept_beside_the_new_one(tmp_path):
    from pipeline.files import write_json
    from pipeline.layout import ReconstructionFiles
    from pipeline.stages.reconstruct import keep_earlier

    files = ReconstructionFiles(tmp_path / "reconstruction")
    assert keep_earlier(files) is None  # nothing there yet
    for ran in ("2026-12-13T10:15:00+0000", "2026-12-13T10:15:00+0000"):
        files.best_mesh("a").parent.mkdir(parents=True)
        write_json(files.record, {"key": "k", "last_run": ran})
        kept = keep_earlier(files)
        assert not files.folder.exists() and (kept / "metrics.json").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "reconstruction-20261213T101500",
        "reconstruction-20261213T101500-2",
    ]


def test_out_must_be_new_empty_or_an_earlier_run(tmp_path):
    from pipeline.errors import CatalogError
    from pipeline.stages.reconstruct import check_out_folder

    check_out_folder(tmp_path / "new")
    (tmp_path / "empty").mkdir()
    check_out_folder(tmp_path / "empty")
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "metrics.json").write_text("{}")
    check_out_folder(tmp_path / "run")
    (tmp_path / "clouds").mkdir()
    (tmp_path / "clouds" / "a.ply").write_text("ply")
    with pytest.raises(CatalogError, match="holds no reconstruction"):
        check_out_folder(tmp_path / "clouds")


def test_observed_members_are_not_retrieved_for_themselves(tiny_space):
    from flows.registry import load_catalog
    from pipeline.records import ModelManifest
    from pipeline.stages.reconstruct import member_shapes

    catalog = load_catalog(tiny_space / "data_catalog.yaml", "tiny")
    model = ModelManifest.current(catalog.store_path, "tiny")
    everyone = sorted(model.shapes)
    latents, points, templates = member_shapes(catalog.store_path, model, model.latents(), exclude={everyone[0]})
    assert sorted(latents) == sorted(points) == sorted(templates) == everyone[1:]
