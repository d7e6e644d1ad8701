"""Reading meshes and labels (pipeline/mesh_io.py): formats, scenes, labels, hostile files."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from pipeline import geometry as geo
from pipeline.errors import InvalidMeshError
from pipeline.mesh_io import MESH_SUFFIXES, find_label_file, load_mesh_file, read_face_labels

# A unit cube written with quads: 8 vertices, 6 polygons, 12 triangles.
CUBE_OBJ = """# cube
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
v 0 0 1
v 1 0 1
v 1 1 1
v 0 1 1
f 1 4 3 2
f 5 6 7 8
f 1 2 6 5
f 2 3 7 6
f 3 4 8 7
f 4 1 5 8
"""


def write(path, content):
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content)
    return path


def test_obj_quads_are_triangulated_in_order(tmp_path):
    raw = load_mesh_file(write(tmp_path / "cube.obj", CUBE_OBJ))
    assert raw.vertices.shape == (8, 3) and raw.faces.shape == (12, 3)
    assert raw.vertices.dtype == np.float64 and raw.faces.dtype == np.int64
    assert raw.face_labels is None
    assert geo.mesh_topology(raw.faces).closed_manifold
    assert geo.mesh_volume(raw.vertices, raw.faces) == pytest.approx(1.0)
    assert raw.source == str(tmp_path / "cube.obj")


def test_obj_slash_syntax_and_negative_indices(tmp_path):
    text = "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvn 0 0 1\nf -3/1/1 -2/1/1 -1/1/1\nf 1//1 2//1 3//1\n"
    raw = load_mesh_file(write(tmp_path / "tri.obj", text))
    np.testing.assert_array_equal(raw.faces, [[0, 1, 2], [0, 1, 2]])


@pytest.mark.parametrize("suffix", [".ply", ".stl", ".off", ".glb"])
def test_other_formats_round_trip(tmp_path, suffix):
    mesh = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    path = tmp_path / f"box{suffix}"
    mesh.export(path)
    raw = load_mesh_file(path)
    v, f, _, _ = geo.clean_mesh(raw.vertices, raw.faces, None, raw.source)
    assert geo.mesh_topology(f).closed_manifold
    assert geo.mesh_volume(v, f) == pytest.approx(6.0, rel=1e-5)


def test_glb_scene_is_concatenated_with_transforms(tmp_path):
    scene = trimesh.Scene()
    a = trimesh.creation.box(extents=(1, 1, 1))
    b = trimesh.creation.icosphere(subdivisions=1, radius=0.5)
    scene.add_geometry(a, node_name="a", transform=trimesh.transformations.translation_matrix([5, 0, 0]))
    scene.add_geometry(b, node_name="b", transform=trimesh.transformations.translation_matrix([0, -3, 0]))
    # The same geometry instanced twice appears twice.
    scene.add_geometry(
        a, node_name="a2", geom_name="geometry_0", transform=trimesh.transformations.translation_matrix([0, 0, 7])
    )
    path = tmp_path / "scene.glb"
    scene.export(path)
    raw = load_mesh_file(path)
    assert len(raw.faces) == 12 + len(b.faces) + 12
    lo, hi = raw.vertices.min(axis=0), raw.vertices.max(axis=0)
    np.testing.assert_allclose(lo, [-0.5, -3.5, -0.5], atol=1e-6)
    np.testing.assert_allclose(hi, [5.5, 0.5, 7.5], atol=1e-6)


def test_seg_labels_per_polygon_or_per_triangle(tmp_path):
    mesh = write(tmp_path / "cube.obj", CUBE_OBJ)
    seg = write(tmp_path / "cube.seg", "\n".join(["0", "1", "2", "2", "1", "-1"]) + "\n")
    assert find_label_file(mesh) == seg
    raw = load_mesh_file(mesh, seg, ["a", "b", "c"])
    np.testing.assert_array_equal(raw.face_labels, [0, 0, 1, 1, 2, 2, 2, 2, 1, 1, -1, -1])
    assert raw.face_labels.dtype == np.int32
    write(seg, "\n".join(str(i % 3) for i in range(12)))
    raw = load_mesh_file(mesh, seg)
    np.testing.assert_array_equal(raw.face_labels, np.arange(12) % 3)


@pytest.mark.parametrize(("rule", "label_of_vertex_0"), [("first", 1), ("last", 0)])
def test_a_vertex_under_two_parts_is_resolved_by_the_rule_and_counted(tmp_path, rule, label_of_vertex_0):
    # Real segmentations overlap at part borders: vertices 0 and 4 are listed under both parts.
    mesh = write(tmp_path / "cube.obj", CUBE_OBJ)
    lab = write(tmp_path / "cube.json", json.dumps({"base": [0, 1, 2, 3, 4], "lid": [0, 4, 5, 6, 7]}))
    raw = load_mesh_file(mesh, lab, ["lid", "base"], label_overlap=rule)
    assert raw.metadata["label_overlaps"] == 2
    labels, n = read_face_labels(lab, np.array([[0, 0, 0]]), 8, ["lid", "base"], overlap=rule)
    assert n == 2 and labels[0] == label_of_vertex_0
    with pytest.raises(InvalidMeshError, match="cube.json: vertex 0 is listed under 'base' and 'lid'"):
        load_mesh_file(mesh, lab, ["lid", "base"], label_overlap="error")


def test_json_vertex_labels_become_face_labels_by_majority(tmp_path):
    mesh = write(tmp_path / "cube.obj", CUBE_OBJ)
    assert find_label_file(mesh) is None
    # Bottom vertices (z = 0) are "base", top ones "lid".
    lab = write(tmp_path / "cube.json", json.dumps({"base": [0, 1, 2, 3], "lid": [4, 5, 6, 7]}))
    assert find_label_file(mesh) == lab
    raw = load_mesh_file(mesh, lab, ["lid", "base"])
    z = raw.vertices[raw.faces].mean(axis=1)[:, 2]
    expected = np.where(z < 0.5, 1, 0)
    bottom_top = (z < 0.01) | (z > 0.99)
    np.testing.assert_array_equal(raw.face_labels[bottom_top], expected[bottom_top])
    # Side triangles have two corners of one label and one of the other: the majority wins.
    side_corners = raw.vertices[raw.faces[~bottom_top]][:, :, 2]
    majority = np.where((side_corners < 0.5).sum(axis=1) >= 2, 1, 0)
    np.testing.assert_array_equal(raw.face_labels[~bottom_top], majority)


def test_seg_preferred_over_json(tmp_path):
    mesh = write(tmp_path / "m.obj", CUBE_OBJ)
    write(tmp_path / "m.json", "{}")
    write(tmp_path / "m.seg", "0\n" * 12)
    assert find_label_file(mesh) == tmp_path / "m.seg"


# ---------------------------------------------------------------------------------------------
# Hostile files: every one an InvalidMeshError naming the file
# ---------------------------------------------------------------------------------------------

POINT_CLOUD_PLY = (
    "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
    "end_header\n0 0 0\n1 0 0\n0 1 0\n"
)

HOSTILE = {
    "empty.obj": ("", "empty"),
    "empty.ply": ("", "empty"),
    "garbage.obj": (bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8)), "no triangles"),
    "garbage.ply": (bytes(np.random.default_rng(1).integers(0, 256, 4096, dtype=np.uint8)), "cannot be read"),
    "garbage.stl": (b"solid x\n this is not an stl \x00\x01\x02", "cannot be read|no triangle"),
    "garbage.glb": (b"glTF\x02\x00\x00\x00garbage-garbage", "cannot be read"),
    "text.obj": ("Dear user,\nthis is a letter, not a mesh.\n", "no triangles"),
    "nan.obj": ("v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n", "non-finite"),
    "inf.off": ("OFF\n3 1 0\n0 0 0\ninf 0 0\n0 1 0\n3 0 1 2\n", "non-finite"),
    "range.obj": ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 5\n", "out of range"),
    "zero.obj": ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n", "out of range"),
    "badnum.obj": ("v 0 0 zero\nf 1 2 3\n", "not numbers"),
    "cloud.ply": (POINT_CLOUD_PLY, "point cloud"),
    "points.obj": ("v 0 0 0\nv 1 0 0\nv 0 1 0\n", "no faces"),
    "shape.xyz": ("0 0 0\n", "unknown mesh format"),
}


@pytest.mark.parametrize("name", sorted(HOSTILE))
def test_hostile_files_raise_invalid_mesh_error_naming_the_file(tmp_path, name):
    content, words = HOSTILE[name]
    path = write(tmp_path / name, content)
    with pytest.raises(InvalidMeshError, match=words) as info:
        load_mesh_file(path)
    assert info.value.source == str(path)
    assert str(path) in str(info.value)


def test_missing_file_and_face_limit(tmp_path):
    with pytest.raises(InvalidMeshError, match="file not found") as info:
        load_mesh_file(tmp_path / "absent.obj")
    assert "absent.obj" in info.value.source
    with pytest.raises(InvalidMeshError, match="too large"):
        load_mesh_file(write(tmp_path / "cube.obj", CUBE_OBJ), max_faces=10)


@pytest.mark.parametrize(
    "label_file, content, names, words",
    [
        ("m.seg", "0\n1\n2\n", None, "3 lines but the mesh has 12 triangles or 6 polygons"),
        ("m.seg", "0\n" * 11 + "x\n", None, "not an integer"),
        ("m.seg", "0\n" * 11 + "5\n", ["a", "b"], "has no name"),
        ("m.seg", "0\n" * 11 + "-2\n", None, "negative"),
        ("m.json", json.dumps({"wing": [0]}), ["seat"], "unknown label 'wing'"),
        ("m.json", json.dumps({"seat": [0, 99]}), ["seat"], "out of range"),
        ("m.json", "{not json", ["seat"], "not valid JSON"),
        ("m.json", json.dumps({"seat": [0]}), None, "needs the catalog's label names"),
    ],
)
def test_bad_label_files_raise_naming_the_label_file(tmp_path, label_file, content, names, words):
    mesh = write(tmp_path / "m.obj", CUBE_OBJ)
    lab = write(tmp_path / label_file, content)
    with pytest.raises(InvalidMeshError, match=words) as info:
        load_mesh_file(mesh, lab, names)
    assert info.value.source == str(lab)


def test_suffixes_cover_the_catalog_formats():
    assert {".obj", ".off", ".ply", ".stl", ".glb", ".gltf"} <= set(MESH_SUFFIXES)


@pytest.mark.parametrize("suffix", [".off", ".ply"])
def test_the_fan_of_one_huge_polygon_is_refused_in_every_format(tmp_path, suffix):
    """Issue 20, finding 5, in the formats trimesh reads (it fans polygons too): one face of 100,000 vertices."""
    n = 100_000
    angles = np.linspace(0, 2 * np.pi, n, endpoint=False)
    vertices = "\n".join(f"{np.cos(a):.6f} {np.sin(a):.6f} 0" for a in angles)
    face = f"{n} " + " ".join(map(str, range(n)))
    if suffix == ".off":
        text = f"OFF\n{n} 1 0\n{vertices}\n{face}\n"
    else:
        properties = "property float x\nproperty float y\nproperty float z"
        faces = "element face 1\nproperty list int int vertex_indices"
        text = f"ply\nformat ascii 1.0\nelement vertex {n}\n{properties}\n{faces}\nend_header\n{vertices}\n{face}\n"
    path = tmp_path / f"fan{suffix}"
    path.write_text(text)
    with pytest.raises(InvalidMeshError, match=f"{path}: vertex 0 is a corner of 99998 triangles \\(more than 4096\\)"):
        load_mesh_file(path)
