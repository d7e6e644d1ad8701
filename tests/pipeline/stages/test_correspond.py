"""The correspond stage: maps in canonical space (at full resolution too), label transfer, the SMS, the
correspondence error against ground truth (known answers); one corrupt shape fails alone."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline import correspondence_error as E
from pipeline import store
from pipeline.records import ModelManifest
from pipeline.stages import correspond
from pipeline.stages.base import run_items

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def _shape(points: np.ndarray, labels: np.ndarray, shift: float = 0.0) -> correspond.CanonicalShape:
    faces = np.array([[0, 1, 2]] * 0, dtype=np.int64).reshape(0, 3)
    return correspond.CanonicalShape(
        vertices=points,
        faces=faces,
        vertex_labels=labels,
        vertices_canonical=points + shift,
        surface_points=points,
        surface_normals=np.zeros_like(points),
        surface_labels=labels,
        surface_canonical=points + shift,
    )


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


def test_full_resolution_maps_have_one_entry_per_input_vertex(copy_space):
    catalog = copy_space
    model = ModelManifest.current(catalog.store_path, "tiny")
    items, context = correspond.plan(catalog, model)
    run = run_items(correspond.SHAPES, catalog.store_path, items, context)
    for sid in run.ready:
        shape, _ = store.read_record(catalog.store_path, "shapes", sid, ["original_vertices"])
        canonical, _ = store.read_record(catalog.store_path, "canonical", sid, ["original_canonical"])
        maps, _ = store.read_record(catalog.store_path, "correspondence", sid)
        n = len(shape["original_vertices"])
        assert canonical["original_canonical"].shape == (n, 3)
        for template in context.templates:
            assert maps[f"{template}__original_index"].shape == (n,)
            n_template = len(
                store.read_record(catalog.store_path, "shapes", template, ["original_vertices"])[0]["original_vertices"]
            )
            assert maps[f"{template}__original_index"].max() < n_template


def _write_mesh(path, vertices, faces, labels):
    import trimesh

    trimesh.Trimesh(vertices, faces, process=False).export(path)
    path.with_suffix(".seg").write_text("\n".join(map(str, labels)) + "\n")


def test_one_mesh_under_rigid_motions_and_a_warp_has_zero_error_for_the_true_map_and_a_shuffled_map_its_own(
    tmp_path,
):
    """Known answers: the input meshes share connectivity (one figure), so the true map is known; canonical
    coordinates equal to the rest positions (a perfect deformation space) score 0, the original-space nearest
    neighbour does not, and a shuffled map scores exactly what its permutation moves vertices by."""
    import yaml

    from flows.registry import load_catalog
    from pipeline.shapes.figure_family import figure_member
    from pipeline.shapes.procedural import LABEL_NAMES
    from pipeline.stages import preprocess

    body = figure_member(2)  # unturned
    rest = body.vertices
    folder = tmp_path / "data" / "01_raw" / "one"
    folder.mkdir(parents=True)
    motions = {"a": (0, 0, 0), "b": (0, 180, 0), "c": (90, 0, 0), "d": (0, 35, 0)}  # d is warped, too
    for name, rotvec in motions.items():
        v = rest @ Rotation.from_rotvec(np.radians(rotvec)).as_matrix().T * (1.5 if name == "c" else 1.0) + 2.0
        if name == "d":
            v = v + 0.03 * np.sin(4.0 * v[:, [1, 2, 0]])  # a smooth warp
        _write_mesh(folder / f"{name}.ply", v, body.faces, body.face_labels)
    entry = {
        "source": {"kind": "directory", "path": "01_raw/one"},
        "label_names": LABEL_NAMES["figure"],
        "preprocess": {"n_surface": 512, "n_occupancy": 512, "normalise": "area"},
        "correspond": {"error_pairs": 6, "sms_pairs": 6, "sms_points": 256},
    }
    (tmp_path / "c.yaml").write_text(yaml.safe_dump({"data_root": "data", "catalogs": {"one": entry}}))
    catalog = load_catalog(tmp_path / "c.yaml", "one")
    run, summary = preprocess.run_in_memory(catalog)
    assert sorted(run.ready) == ["a", "b", "c", "d"]
    assert set(summary["alignment"]["turned"]) == {"b", "c", "d"}  # the rigid motions are undone
    shapes = {sid: store.read_record(catalog.store_path, "shapes", sid)[0] for sid in run.ready}
    for arrays in shapes.values():
        assert len(arrays["original_vertices"]) == len(rest)  # one entry per input vertex, in its order
    # after alignment the rigid copies coincide in the normalised frame
    np.testing.assert_allclose(shapes["b"]["original_vertices"], shapes["a"]["original_vertices"], atol=1e-4)

    def canonical(placed: dict[str, np.ndarray]) -> dict:
        for sid, arrays in shapes.items():
            record = {
                "surface_canonical": arrays["surface_points"],
                "vertices_canonical": arrays["vertices"],
                "original_canonical": placed.get(sid, rest).astype(np.float32),
            }
            store.write_record(catalog.store_path, "canonical", sid, record, {"key": "known"})
        return correspond.score(catalog.store_path, run.ready, catalog.config("correspond"))[1]

    true = canonical({})
    assert true["canonical"]["mean_error"] == 0.0 and true["canonical"]["within"]["0.02"] == 1.0
    assert true["original"]["mean_error"] > 0.0 and true["canonical"]["pairs"] == 6  # every pair, both ways
    assert true["canonical"]["n"] == 12 * len(rest)

    perm = np.random.default_rng(0).permutation(len(rest))  # vertex v of d sits where vertex perm[v] should
    shuffled = canonical({"d": rest[perm]})
    inverse = np.argsort(perm)
    expected = []
    for sid in "abc":
        other, d = shapes[sid]["original_vertices"].astype(np.float64), shapes["d"]["original_vertices"]
        expected.append(E.map_errors(d, inverse))  # x -> d: lands on d's vertex perm^-1(v)
        expected.append(E.map_errors(other, perm))  # d -> x: lands on x's vertex perm(v)
    mean = (np.concatenate(expected).sum()) / (12 * len(rest))  # the 3 other pairs score 0
    assert shuffled["canonical"]["mean_error"] == pytest.approx(mean, rel=1e-6)


def test_an_edited_canonical_metadata_file_fails_the_recompute_naming_it_never_garbage(copy_space):
    """Issue 20, finding 1, as found: canonical/X/vertices_canonical/zarr.json edited (float32 -> int32, valid
    JSON) and X's correspondence forced to recompute: it recomputed from garbage (distances up to 1.9e9).
    Now the read names the file, X fails (retried next run), and once canonicalize has recomputed the
    record, X's maps are the ones of a clean run."""
    from pipeline.stages import canonicalize

    catalog = copy_space
    model = ModelManifest.current(catalog.store_path, "tiny")
    items, context = correspond.plan(catalog, model)
    run_items(correspond.SHAPES, catalog.store_path, items, context)
    shape = next(item.id for item in items if item.id not in context.templates)
    reference, _ = store.read_record(catalog.store_path, "correspondence", shape)
    meta = catalog.store_path / "canonical" / shape / "vertices_canonical" / "zarr.json"
    meta.write_text(meta.read_text().replace('"data_type": "float32"', '"data_type": "int32"'))
    chunk = next(p for p in (catalog.store_path / "correspondence" / shape).rglob("c/*") if p.is_file())
    data = chunk.read_bytes()
    chunk.write_bytes(data[:8] + bytes(b ^ 0xFF for b in data[8:12]) + data[12:])

    run = run_items(correspond.SHAPES, catalog.store_path, items, context)
    (failure,) = run.failures
    assert failure.shape_id == shape and failure.retry and str(meta) in failure.reason
    assert "array metadata differs" in failure.reason and shape not in run.ready

    ctx = canonicalize.Context(catalog.store_path, model.checkpoint, model.latent_table, 4096)
    fixed = run_items(canonicalize.SHAPES, catalog.store_path, canonicalize.plan(model), ctx)
    assert [(o.id, o.ok) for o in fixed.outcomes] == [(shape, True)]
    again = run_items(correspond.SHAPES, catalog.store_path, items, context)
    assert [(o.id, o.ok) for o in again.outcomes] == [(shape, True)] and not again.failures
    maps, _ = store.read_record(catalog.store_path, "correspondence", shape)
    assert maps.keys() == reference.keys()
    for name, values in reference.items():
        np.testing.assert_allclose(maps[name], values, atol=1e-5, err_msg=name)


def test_an_altered_score_file_is_named_and_written_anew_never_embedded(copy_space):
    """Issue 20's random draws: sms.md or sms.json altered or deleted after a finished run was trusted (no
    ledger held them): `verify` said nothing, the next run said "up to date" and the report embedded the
    altered table. Now the correspond manifest keeps their ledger; a changed file is named and scored anew."""
    from pipeline.records import CorrespondManifest
    from pipeline.verify import SCORES, verify_catalog

    catalog = copy_space
    items, context = correspond.plan(catalog, ModelManifest.current(catalog.store_path, "tiny"))
    run = run_items(correspond.SHAPES, catalog.store_path, items, context)
    sms, errors = correspond.score(catalog.store_path, run.ready, catalog.config("correspond"))
    files = correspond.write_scores(catalog, sms, errors)
    correspond.finish(catalog, run, context.templates, sms, errors, 0.0, files)
    manifest = CorrespondManifest.read(catalog.store_path)
    assert set(manifest.files) == {"sms.json", "sms.md"} and correspond.scores_problem(catalog, manifest) is None
    assert verify_catalog(catalog).ok
    table = catalog.layout.sms_table
    table.write_text(table.read_text().replace("0.", "0.9", 1))  # same size or not: another table
    assert f"{table}:" in correspond.scores_problem(catalog, manifest)
    found = verify_catalog(catalog)
    assert list(found.damaged) == [SCORES] and str(table) in found.damaged[SCORES]
    catalog.layout.sms_json.unlink()
    assert correspond.scores_problem(catalog, manifest) == f"{catalog.layout.sms_json}: file missing"
    rewritten = correspond.write_scores(catalog, sms, errors)
    assert rewritten == manifest.files  # the same scores: the same bytes
