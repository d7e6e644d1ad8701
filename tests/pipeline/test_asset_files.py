"""Asset files that MeshLab (pymeshlab), trimesh and the project's own reader open whatever the catalog's
names and frames (issue 22): no header line over PLY_LINE_LIMIT, the metadata read back equal."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import trimesh

from pipeline import assets as A
from pipeline.assets.files import PLY_LINE_LIMIT
from pipeline.errors import InvalidMeshError

# Long, spaced, accented and control-character names: each would make a header line of hundreds of
# characters (MeshLab refuses lines of 510 and more).
LONG_NAMES = [
    "seat " * 60,
    " back rest with a leading space",
    "trailing space ",
    "pied arri\u00e8re gauche   \u00e0 roulettes",
    "x" * 700,
    'back\\slash and "quotes"\tand a tab\nand a newline',
    " " * 300,
]


def _mesh():
    m = trimesh.creation.icosphere(subdivisions=2, radius=0.4)
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    rng = np.random.default_rng(0)
    labels = rng.integers(-1, len(LONG_NAMES), len(v))
    return A.AnnotatedMesh(v, f, rng.uniform(-0.5, 0.5, (len(v), 3)), labels, rng.integers(0, 99, len(v)))


def _meta():
    rng = np.random.default_rng(1)
    frame = rng.normal(size=(4, 4)) * 1e3  # full-precision floats: the JSON of two 4x4s alone is ~800 chars
    return {
        "template": "t" * 250,
        "target": "u",
        "frame": "target original",
        "to_original": frame.tolist(),
        "to_normalised": np.linalg.inv(frame).tolist(),
        "label_names": LONG_NAMES,
        "model_checkpoint_sha256": "0123456789abcdef" * 4,
    }


def _header_lines(path) -> list[str]:
    raw = path.read_bytes()
    return raw[: raw.index(b"end_header")].decode("ascii").splitlines()


def _opens_everywhere(path, mesh_like) -> None:
    """The file opens in pymeshlab and trimesh with the right vertex and face counts."""
    import pymeshlab

    n_vertices, n_faces = len(mesh_like["vertices"]), len(mesh_like["faces"])
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(path))
    assert (ms.current_mesh().vertex_number(), ms.current_mesh().face_number()) == (n_vertices, n_faces)
    loaded = trimesh.load(path, process=False)
    assert loaded.vertices.shape == (n_vertices, 3) and loaded.faces.shape == (n_faces, 3)


def test_long_names_and_frames_give_short_header_lines_and_read_back_equal(tmp_path):
    mesh, meta = _mesh(), _meta()
    comments = [f"template {meta['template']}", "target u", "resolution simplified"]
    path = A.write_asset_ply(tmp_path / "a.ply", mesh, comments, meta)
    lines = _header_lines(path)
    assert max(map(len, lines)) <= PLY_LINE_LIMIT < 510
    assert sum(line.startswith("comment shapeflow ") for line in lines) > 5  # the JSON is cut over lines
    back = A.read_asset_ply(path)
    assert back["metadata"] == meta  # exact: spaces at the cuts, escapes and floats included
    assert A.load_asset_trimesh(path).metadata == meta
    _opens_everywhere(path, back)
    # the readable lines: a long label shortened, a long free comment continued on the next lines
    assert (
        "label 0 " + " ".join(LONG_NAMES[0].split())[: PLY_LINE_LIMIT - 3 - len("comment label 0 ")] + "..."
        in (back["comments"])
    )
    assert "label 3 pied arri\\xe8re gauche \\xe0 roulettes" in back["comments"]
    assert "".join(c for c in back["comments"] if c.startswith(("template", "tttt"))) == comments[0]
    glb = A.write_asset_glb(tmp_path / "a.glb", mesh, meta)
    assert A.read_asset_glb(glb)["metadata"] == meta and A.load_asset_trimesh(glb).metadata == meta


def test_metadata_written_on_one_line_before_reads_back(tmp_path):
    meta = {"template": "t", "label_names": ["seat", "back"]}
    path = A.write_asset_ply(tmp_path / "old.ply", _mesh(), [f"shapeflow {json.dumps(meta)}"])
    assert A.read_asset_ply(path)["metadata"] == meta


def test_a_missing_metadata_line_is_named(tmp_path):
    path = A.write_asset_ply(tmp_path / "a.ply", _mesh(), metadata=_meta())
    raw = path.read_bytes()
    start = raw.index(b"comment shapeflow 2/")
    path.write_bytes(raw[:start] + raw[raw.index(b"\n", start) + 1 :])
    with pytest.raises(InvalidMeshError, match=r"a\.ply.*metadata comment lines \[2\] missing"):
        A.read_asset_ply(path)


@pytest.mark.usefixtures("torch_one_thread")
def test_a_library_with_long_label_names_opens_in_meshlab_and_trimesh(copy_space):
    """The stage's own files, simplified and full resolution, in the target's original frame (its
    transforms in full precision), for a catalog whose label names are long; their QA rows carry the
    verdict of their own figures, at both resolutions."""
    from pipeline import store
    from pipeline.records import ModelManifest, read_manifest
    from pipeline.stages import assets, report
    from pipeline.stages.base import run_items
    from pipeline.stages.correspond import load_canonical_shape

    names = tuple(f"{name} " + "very long part name " * 12 for name in copy_space.label_names)
    cfg = dataclasses.replace(copy_space.config("assets"), top_k=1, formats=("ply", "glb"), frame="original")
    catalog = dataclasses.replace(copy_space, label_names=names, settings={**copy_space.settings, "assets": cfg})
    items, context = assets.plan(catalog, ModelManifest.current(catalog.store_path, "tiny"))
    run = run_items(assets.PAIRS, catalog.store_path, items[:2], context)
    summary = assets.finish(catalog, run, 0.0)
    assert len(run.ready) == 2 and summary["indexed"] == 2
    for aid in run.ready:
        row = run.records[aid]["row"]
        assert row["file_full_ply"]  # the tiny chairs keep their input meshes
        for key in ("file_ply", "file_full_ply"):
            path = catalog.layout.assets / row[key]
            assert max(map(len, _header_lines(path))) <= PLY_LINE_LIMIT
            back = A.read_asset_ply(path)
            _opens_everywhere(path, back)
            glb = A.read_asset_glb(path.with_suffix(".glb"))
            assert back["metadata"] == glb["metadata"] and back["metadata"]["label_names"] == list(names)
            frame = store.read_record(catalog.store_path, "shapes", row["target"])[1]["frame"]["to_original"]
            assert back["metadata"]["to_normalised"] == np.linalg.inv(np.asarray(frame)).tolist()  # exact floats
        # the QA row: the verdict from its own figures, the squeeze a positive number
        assert row["clean"] == A.verdict(row)[0] and row["flaws"] == A.verdict(row)[1]
        assert 0 < row["smallest_local_squeeze"] < 10
        # the full-resolution asset's own figures, against the template's input mesh
        moved, _ = store.read_record(catalog.store_path, "assets", aid, ["original_vertices"])
        template = load_canonical_shape(catalog.store_path, row["template"])
        full = A.surface_quality(moved["original_vertices"], template.original_faces, template.original_vertices)
        assert {k: row[f"full_{k}"] for k in assets.FULL_QUALITY} == {k: full[k] for k in assets.FULL_QUALITY}
        assert row["full_clean"] == A.verdict(full)[0]
    assert summary["clean"] == sum(run.records[aid]["row"]["clean"] for aid in run.ready)
    # the command's summary line and the Prefect artifact's description say the share of clean assets
    from flows.assets import clean_line, describe

    line = f"{summary['clean']} of 2 assets clean ({summary['clean'] / 2:.0%}), {summary['full_clean']} of 2 at full"
    assert clean_line(summary).startswith(line) and line in describe(summary)
    # the report says the share of clean assets, and its table has the verdict
    data = report.build_report_data(catalog, {"assets": read_manifest(catalog.store_path, "assets")})
    share = f"{summary['clean']} of 2 assets clean ({summary['clean'] / 2:.0%}"
    assert data.run_info["asset library"].startswith(share)
    assert f"at full resolution {summary['full_clean']} of 2 clean" in data.run_info["asset library"]
    assert [r["clean"] for r in data.asset_table] == [
        run.records[r["asset_id"]]["row"]["clean"] for r in data.asset_table
    ]


@pytest.mark.usefixtures("torch_one_thread")
def test_full_quality_off_leaves_the_full_resolution_columns_unmeasured(copy_space):
    from flows.assets import clean_line
    from pipeline.records import ModelManifest
    from pipeline.stages import assets
    from pipeline.stages.base import run_items

    cfg = dataclasses.replace(copy_space.config("assets"), top_k=1, full_quality=False)
    catalog = dataclasses.replace(copy_space, settings={**copy_space.settings, "assets": cfg})
    items, context = assets.plan(catalog, ModelManifest.current(catalog.store_path, "tiny"))
    run = run_items(assets.PAIRS, catalog.store_path, items[:1], context)
    row = run.records[run.ready[0]]["row"]
    assert row["file_full_ply"] and all(row[f"full_{k}"] is None for k in assets.FULL_QUALITY)
    assert isinstance(row["clean"], bool)  # the simplified asset is measured all the same
    summary = assets.finish(catalog, run, 0.0)
    assert summary["full_indexed"] == 0 and "at full resolution" not in clean_line(summary)
