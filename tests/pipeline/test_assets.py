"""Asset files (PLY, GLB) round trips, canonical colours, asset quality checks and the library index."""

import json
import struct
from pathlib import Path

import numpy as np
import pytest
import trimesh

from pipeline import assets as A
from pipeline.errors import InvalidMeshError
from pipeline.geometry import sample_surface


@pytest.fixture
def sphere():
    m = trimesh.creation.icosphere(subdivisions=2, radius=0.4)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def _annotations(n, seed=0):
    rng = np.random.default_rng(seed)
    canonical = rng.uniform(-0.6, 0.6, (n, 3))
    labels = rng.integers(-1, 5, n)
    index = rng.integers(0, 10_000, n)
    return canonical, labels, index


def _box(center, size=1.0):
    b = trimesh.creation.box(extents=(size, size, size))
    b.apply_translation(center)
    return np.asarray(b.vertices), np.asarray(b.faces)


def _concat(*meshes):
    vs, fs, off = [], [], 0
    for v, f in meshes:
        vs.append(v)
        fs.append(f + off)
        off += len(v)
    return np.vstack(vs), np.vstack(fs)


# ---------------------------------------------------------------------------------------------------
# Colours


def test_canonical_colors_fixed_box():
    c = np.array([[-0.55, -0.55, -0.55], [0.55, 0.55, 0.55], [0.0, 0.0, 0.0], [-2.0, 0.275, 9.0]])
    rgba = A.canonical_colors(c)
    assert rgba.dtype == np.uint8 and rgba.shape == (4, 4)
    np.testing.assert_array_equal(rgba[0], [0, 0, 0, 255])
    np.testing.assert_array_equal(rgba[1], [255, 255, 255, 255])
    np.testing.assert_array_equal(rgba[2], [128, 128, 128, 255])  # 127.5 rounds to even
    np.testing.assert_array_equal(rgba[3], [0, 191, 255, 255])  # clipped; 0.75 x 255 = 191.25
    # The same canonical point gets the same colour whatever else is in its shape.
    np.testing.assert_array_equal(A.canonical_colors(c[2:3]), rgba[2:3])
    np.testing.assert_array_equal(A.canonical_colors(c, lo=0.0, hi=1.0)[2], [0, 0, 0, 255])


# ---------------------------------------------------------------------------------------------------
# PLY


def test_ply_round_trip_exact(tmp_path, sphere):
    v, f = sphere
    canonical, labels, index = _annotations(len(v))
    dist = np.random.default_rng(1).random(len(v))
    path = A.write_asset_ply(
        tmp_path / "a.ply",
        A.AnnotatedMesh(v, f, canonical, labels, index, dist),
        comments=["template chair_1", "target\nchair_2"],
    )
    back = A.read_asset_ply(path)
    np.testing.assert_array_equal(back["vertices"], v.astype(np.float32))
    np.testing.assert_array_equal(back["faces"], f)
    np.testing.assert_array_equal(back["canonical"], canonical.astype(np.float32))
    np.testing.assert_array_equal(back["label"], labels)
    np.testing.assert_array_equal(back["target_vertex"], index)
    np.testing.assert_array_equal(back["target_distance"], dist.astype(np.float32))
    np.testing.assert_array_equal(back["colors"], A.canonical_colors(canonical))
    assert back["comments"] == ["template chair_1", "target chair_2"]
    assert list(back["properties"]) == [
        "x",
        "y",
        "z",
        "red",
        "green",
        "blue",
        "alpha",
        "canonical_x",
        "canonical_y",
        "canonical_z",
        "label",
        "quality",
        "target_vertex",
        "target_distance",
    ]
    # Without distances the property is absent; nothing is left behind but the file.
    A.write_asset_ply(tmp_path / "b.ply", A.AnnotatedMesh(v, f, canonical, labels, index))
    assert "target_distance" not in A.read_asset_ply(tmp_path / "b.ply")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.ply", "b.ply"]


def test_ply_opens_in_a_standard_reader(tmp_path, sphere):
    v, f = sphere
    canonical, labels, index = _annotations(len(v))
    path = A.write_asset_ply(tmp_path / "a.ply", A.AnnotatedMesh(v, f, canonical, labels, index))
    m = trimesh.load(path, process=False)
    assert m.vertices.shape == v.shape and m.faces.shape == f.shape
    np.testing.assert_allclose(m.vertices, v, atol=1e-7)
    np.testing.assert_array_equal(m.faces, f)
    np.testing.assert_array_equal(m.visual.vertex_colors, A.canonical_colors(canonical))


META = {
    "template": "t",
    "target": "u",
    "frame": "target normalised",
    "to_original": np.eye(4).tolist(),
    "label_names": ["back", "seat rest", "leg", "arm", "base"],
}


def test_ply_carries_label_names_and_transform_that_pymeshlab_and_trimesh_read(tmp_path, sphere):
    import pymeshlab

    v, f = sphere
    canonical, labels, index = _annotations(len(v))
    path = A.write_asset_ply(tmp_path / "a.ply", A.AnnotatedMesh(v, f, canonical, labels, index), metadata=META)
    back = A.read_asset_ply(path)
    assert back["metadata"] == META and "label 1 seat rest" in back["comments"]
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(path))
    mesh = ms.current_mesh()
    np.testing.assert_array_equal(mesh.vertex_scalar_array(), labels)  # the label is the vertex quality
    ms.compute_new_custom_scalar_attribute_per_vertex(name="label", expr="q")  # as a named attribute
    np.testing.assert_array_equal(mesh.vertex_custom_scalar_attribute_array("label"), labels)
    np.testing.assert_allclose(mesh.vertex_matrix(), v, atol=1e-6)
    tm = A.load_asset_trimesh(path)  # trimesh, with the annotations in public attributes
    np.testing.assert_array_equal(tm.vertex_attributes["label"], labels)
    np.testing.assert_allclose(tm.vertex_attributes["canonical"], canonical, atol=1e-6)
    assert tm.metadata["label_names"] == META["label_names"] and tm.metadata["to_original"] == META["to_original"]
    glb = A.write_asset_glb(tmp_path / "a.glb", A.AnnotatedMesh(v, f, canonical, labels, index), META)
    assert A.read_asset_glb(glb)["metadata"] == META
    assert A.load_asset_trimesh(glb).metadata["label_names"] == META["label_names"]


def test_ply_errors_name_the_file(tmp_path, sphere):
    v, f = sphere
    canonical, labels, index = _annotations(len(v))
    bad = tmp_path / "bad.ply"
    bad.write_text("not a mesh")
    with pytest.raises(InvalidMeshError, match="bad.ply"):
        A.read_asset_ply(bad)
    with pytest.raises(InvalidMeshError, match="x.ply: labels"):
        A.write_asset_ply(tmp_path / "x.ply", A.AnnotatedMesh(v, f, canonical, labels[:-1], index))
    with pytest.raises(InvalidMeshError, match="out of range"):
        A.write_asset_ply(tmp_path / "x.ply", A.AnnotatedMesh(v, f + len(v), canonical, labels, index))
    truncated = tmp_path / "t.ply"
    A.write_asset_ply(truncated, A.AnnotatedMesh(v, f, canonical, labels, index))
    truncated.write_bytes(truncated.read_bytes()[:-10])
    with pytest.raises(InvalidMeshError, match="truncated"):
        A.read_asset_ply(truncated)


# ---------------------------------------------------------------------------------------------------
# GLB


def test_glb_round_trip_through_trimesh(tmp_path, sphere):
    v, f = sphere
    canonical, labels, index = _annotations(len(v))
    path = A.write_asset_glb(
        tmp_path / "a.glb",
        A.AnnotatedMesh(v, f, canonical, labels, index),
        metadata={"template": "chair_1", "target": "chair_2"},
    )
    back = A.read_asset_glb(path)
    assert back["vertices"].shape == v.shape
    np.testing.assert_array_equal(back["vertices"], v.astype(np.float32))  # same order, no welding
    np.testing.assert_array_equal(back["faces"], f)
    np.testing.assert_array_equal(back["canonical"], canonical.astype(np.float32))
    np.testing.assert_array_equal(back["label"], labels)  # -1 included
    np.testing.assert_array_equal(back["target_vertex"], index)
    np.testing.assert_array_equal(back["colors"], A.canonical_colors(canonical))


def test_glb_container_is_well_formed(tmp_path, sphere):
    v, f = sphere
    canonical, labels, index = _annotations(len(v))
    raw = A.write_asset_glb(
        tmp_path / "a.glb", A.AnnotatedMesh(v, f, canonical, labels, index), metadata={"template": "t"}
    ).read_bytes()
    magic, version, length = struct.unpack_from("<4sII", raw, 0)
    assert (magic, version, length) == (b"glTF", 2, len(raw))
    js_len, js_type = struct.unpack_from("<I4s", raw, 12)
    assert js_type == b"JSON" and js_len % 4 == 0
    gltf = json.loads(raw[20 : 20 + js_len])
    bin_len, bin_type = struct.unpack_from("<I4s", raw, 20 + js_len)
    assert bin_type == b"BIN\0" and bin_len == gltf["buffers"][0]["byteLength"] and bin_len % 4 == 0
    prim = gltf["meshes"][0]["primitives"][0]
    assert set(prim["attributes"]) == {"POSITION", "COLOR_0", "_CANONICAL", "_LABEL", "_TARGET_VERTEX"}
    assert gltf["meshes"][0]["extras"] == {"template": "t"}
    for view in gltf["bufferViews"]:
        assert view["byteOffset"] % 4 == 0 and view["byteOffset"] + view["byteLength"] <= bin_len
    pos = gltf["accessors"][prim["attributes"]["POSITION"]]
    np.testing.assert_allclose(pos["min"], v.min(0), atol=1e-7)
    # Application-specific attributes must not be unsigned ints (glTF 2.0): ours are floats.
    for key in ("_LABEL", "_TARGET_VERTEX", "_CANONICAL"):
        assert gltf["accessors"][prim["attributes"][key]]["componentType"] == 5126


def test_glb_refuses_indices_float32_cannot_hold(tmp_path, sphere):
    v, f = sphere
    canonical, labels, index = _annotations(len(v))
    index[3] = 1 << 24
    with pytest.raises(InvalidMeshError, match="2\\^24"):
        A.write_asset_glb(tmp_path / "a.glb", A.AnnotatedMesh(v, f, canonical, labels, index))
    assert not list(tmp_path.iterdir())


# ---------------------------------------------------------------------------------------------------
# Triangle-triangle test and self-intersection


def _segment_hits_triangle(a, b, t):
    n = np.cross(t[1] - t[0], t[2] - t[0])
    da, db = n @ (a - t[0]), n @ (b - t[0])
    if da * db > 0 or da == db:
        return False
    x = a + da / (da - db) * (b - a)
    return all(np.cross(t[(k + 1) % 3] - t[k], x - t[k]) @ n >= 0 for k in range(3))


def test_triangle_pairs_match_an_edge_crossing_reference():
    # In general position two triangles meet iff an edge of one crosses the other.
    rng = np.random.default_rng(0)
    ta, tb = rng.uniform(0, 1, (2000, 3, 3)), rng.uniform(0, 1, (2000, 3, 3))
    ref = np.array(
        [
            any(_segment_hits_triangle(x[i], x[(i + 1) % 3], y) for x, y in ((a, b), (b, a)) for i in range(3))
            for a, b in zip(ta, tb, strict=True)
        ]
    )
    got = A.triangles_intersect(ta, tb)
    assert 0.1 < ref.mean() < 0.9
    np.testing.assert_array_equal(got, ref)


def test_coplanar_triangles():
    t = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    cases = {
        "overlap": (t + [0.2, 0.2, 0], True),
        "contained": (t * 0.2 + [0.1, 0.1, 0], True),
        "apart": (t + [2.0, 0, 0], False),
        "touch at a vertex": (t + [1.0, 0, 0], True),
        "collinear edges apart": (t + [1.5, 0, 0], False),
        "parallel plane": (t + [0.0, 0, 0.1], False),
    }
    other = np.stack([c[0] for c in cases.values()])
    got = A.triangles_intersect(np.broadcast_to(t, other.shape), other)
    assert dict(zip(cases, got.tolist(), strict=True)) == {k: c[1] for k, c in cases.items()}
    # And the other way round.
    got2 = A.triangles_intersect(other, np.broadcast_to(t, other.shape))
    np.testing.assert_array_equal(got, got2)


def test_broad_phase_misses_no_pair():
    # A soup of random triangles of mixed sizes: the grid must find every pair the all-pairs test finds.
    rng = np.random.default_rng(5)
    n = 150
    centers = rng.uniform(0, 1, (n, 1, 3))
    sizes = np.where(rng.random((n, 1, 1)) < 0.1, 0.6, 0.08)
    v = (centers + sizes * rng.normal(size=(n, 3, 3))).reshape(-1, 3)
    f = np.arange(3 * n).reshape(n, 3)
    got = A.self_intersecting_pairs(v, f, pair_chunk=97)
    i, j = np.triu_indices(n, 1)
    hit = A.triangles_intersect(v[f[i]], v[f[j]], eps=1e-10 * np.linalg.norm(np.ptp(v, axis=0)))
    ref = np.stack([i[hit], j[hit]], 1)
    assert len(ref) > 20
    np.testing.assert_array_equal(got, ref)
    assert len(A.self_intersecting_pairs(v, f, stop_at_first=True)) >= 1


def test_faces_sharing_a_vertex_or_an_edge():
    s, a, b = [0.0, 0, 0], [1.0, 0, 0], [0.0, 1, 0]
    cases = {
        "fold through a shared vertex": ([s, a, b, [0.3, 0.3, 1], [0.3, 0.3, -1]], [[0, 1, 2], [0, 3, 4]], 1),
        "touch only at the shared vertex": (
            [s, a, b, [-0.3, -0.3, 1], [-0.3, -0.3, -1]],
            [[0, 1, 2], [0, 3, 4]],
            0,
        ),
        "coplanar fan, apart": ([s, a, b, [-1, 0.1, 0], [-1, -1, 0]], [[0, 1, 2], [0, 3, 4]], 0),
        "coplanar fan, overlapping": ([s, a, b, [0.5, 0.1, 0], [0.1, 0.5, 0]], [[0, 1, 2], [0, 3, 4]], 1),
        "edge neighbour, flat": ([s, a, b, [1, 1, 0]], [[0, 1, 2], [1, 3, 2]], 0),
        "edge neighbour, bent": ([s, a, b, [1, 1, 0.5]], [[0, 1, 2], [1, 3, 2]], 0),
        "edge neighbour folded onto it": ([s, a, b, [0.2, 0.2, 0]], [[0, 1, 2], [1, 3, 2]], 1),
    }
    got = {k: len(A.self_intersecting_pairs(np.array(v), np.array(f))) for k, (v, f, _) in cases.items()}
    assert got == {k: c[2] for k, c in cases.items()}


def test_self_intersections_agree_with_meshlab():
    pymeshlab = pytest.importorskip("pymeshlab")
    path = Path(pymeshlab.__file__).parent / "tests" / "sample_meshes" / "cow.obj"
    if not path.is_file():
        pytest.skip("pymeshlab's sample cow.obj is not in this wheel")
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(path))
    v, f = ms.current_mesh().vertex_matrix(), ms.current_mesh().face_matrix()
    ms.compute_selection_by_self_intersections_per_face()
    expected = ms.current_mesh().face_selection_array()
    pairs = A.self_intersecting_pairs(v, f, vertex_ids=A.weld_ids(v))
    mine = np.zeros(len(f), dtype=bool)
    mine[pairs.ravel()] = True
    assert expected.sum() > 50  # this sample model crosses itself in places
    np.testing.assert_array_equal(mine, expected)


def test_self_intersection_of_boxes():
    apart = _concat(_box([0, 0, 0]), _box([3, 0, 0]))
    nested = _concat(_box([0, 0, 0]), _box([0.1, 0, 0], size=0.5))
    crossing = _concat(_box([0, 0, 0]), _box([0.5, 0.3, 0.2]))
    assert len(A.self_intersecting_pairs(*apart)) == 0
    assert len(A.self_intersecting_pairs(*nested)) == 0
    pairs = A.self_intersecting_pairs(*crossing)
    assert len(pairs) > 0 and np.all(pairs[:, 0] < 12) and np.all(pairs[:, 1] >= 12)


def test_split_vertices_are_welded_for_adjacency(sphere):
    v, f = sphere
    soup_v = v[f].reshape(-1, 3)  # every face with its own three vertices, as some files store meshes
    soup_f = np.arange(len(soup_v)).reshape(-1, 3)
    assert len(A.self_intersecting_pairs(soup_v, soup_f)) > 0  # neighbours "touch" along shared edges
    assert len(A.self_intersecting_pairs(soup_v, soup_f, vertex_ids=A.weld_ids(soup_v))) == 0
    assert not A.asset_quality(soup_v, soup_f, soup_v, v, n_samples=2000)["self_intersects"]


# ---------------------------------------------------------------------------------------------------
# asset_quality


def test_unmoved_closed_mesh_is_perfect(sphere):
    v, f = sphere
    target = sample_surface(v, f, 3000, 7).points
    q = A.asset_quality(v, f, v, target, n_samples=3000, seed=7)
    assert q["chamfer_l1"] == 0.0  # the same samples as the target's
    assert q["volume_ratio"] == 1.0
    assert q["degenerate_faces"] == 0 and q["collapsed_faces"] == 0 and q["flipped_faces"] == 0
    assert q["self_intersects"] is False and q["template_self_intersects"] is False
    assert q["closed"] is True and q["template_closed"] is True and q["clean"] is True and q["flaws"] == ""
    assert (q["n_vertices"], q["n_faces"]) == (len(v), len(f))
    assert "normal_consistency" not in q  # only with target normals


def test_normal_consistency_when_target_normals_given(sphere):
    v, f = sphere
    s = sample_surface(v, f, 4000, 1)
    target, normals = s.points, s.normals
    q = A.asset_quality(v, f, v, target, normals, n_samples=4000, seed=1)
    assert q["normal_consistency"] == pytest.approx(1.0)


def test_uniform_scale_and_rigid_motion(sphere):
    v, f = sphere
    for s in (0.5, 1.7):
        q = A.asset_quality(v * s, f, v, v, n_samples=500)
        assert q["volume_ratio"] == pytest.approx(s**3, rel=1e-12)
        assert q["degenerate_faces"] == 0 and not q["self_intersects"]
    rot = trimesh.transformations.rotation_matrix(2.5, [1, 2, 3])[:3, :3]
    q = A.asset_quality(v @ rot.T + [0.3, 0, 0], f, v, v, n_samples=500)
    assert q["volume_ratio"] == pytest.approx(1.0, rel=1e-12) and q["flipped_faces"] == 0


def test_flattened_face_is_degenerate(sphere):
    v, f = sphere
    moved = v.copy()
    a, b, c = f[10]
    moved[c] = 0.5 * (v[a] + v[b])  # face 10 becomes a segment
    q = A.asset_quality(moved, f, v, v, n_samples=500)
    assert q["collapsed_faces"] == 1 and q["flipped_faces"] == 0 and q["degenerate_faces"] == 1


def test_folded_faces_are_flipped():
    # A flat 5x5 grid; pushing the middle vertex past the far edges of some of its triangles folds them.
    n = 5
    xs, ys = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float), indexing="ij")
    v = np.stack([xs.ravel(), ys.ravel(), np.zeros(n * n)], 1)
    k = np.arange(n * n).reshape(n, n)
    f = np.array(
        [
            t
            for i in range(n - 1)
            for j in range(n - 1)
            for t in ((k[i, j], k[i + 1, j], k[i + 1, j + 1]), (k[i, j], k[i + 1, j + 1], k[i, j + 1]))
        ]
    )
    moved = v.copy()
    moved[k[2, 2]] += [1.5, 1.5, 0.0]
    tri = moved[f]
    signed = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])[:, 2]  # rest: all +1
    expected = int((signed < 0).sum())
    assert expected >= 2
    q = A.asset_quality(moved, f, v, v, n_samples=200)
    assert q["flipped_faces"] == expected and q["degenerate_faces"] == expected
    assert np.isnan(q["volume_ratio"])  # an open flat sheet encloses nothing
    assert q["self_intersects"]  # the folded faces lie on their neighbours


def test_cap_pushed_through_the_mesh_self_intersects(sphere):
    v, f = sphere
    dented = v.copy()
    dented[v[:, 2] > 0.15] *= 0.5  # the cap pulled towards the centre: a dent, no crossing
    assert not A.asset_quality(dented, f, v, v, n_samples=500)["self_intersects"]
    through = v.copy()
    through[v[:, 2] > 0.2, 2] -= 0.9  # the cap goes through the bottom
    q = A.asset_quality(through, f, v, v, n_samples=500)
    assert q["self_intersects"] and q["self_intersecting_pairs"] > 0
    # the template was clean: the deformation's fault, and the asset is not clean though still closed
    assert not q["template_self_intersects"] and q["closed"] and not q["clean"]
    assert q["flaws"] == "self-intersects (the deformation)"


def test_quality_rejects_bad_input(sphere):
    v, f = sphere
    bad = v.copy()
    bad[0, 0] = np.inf
    with pytest.raises(InvalidMeshError, match="chair_3: non-finite"):
        A.asset_quality(bad, f, v, v, name="chair_3")
    with pytest.raises(InvalidMeshError, match="rest vertices"):
        A.asset_quality(v, f, v[:-1], v)


# ---------------------------------------------------------------------------------------------------
# Closed or not, the template's own state, the local squeeze, the verdict


def test_closed_cube_deformed_by_identity_is_closed_and_clean():
    v, f = _box([0.0, 0.0, 0.0])
    assert A.closed_surface(f)
    q = A.asset_quality(v, f, v, v, n_samples=500)
    assert q["closed"] and q["template_closed"] and not q["self_intersects"] and not q["template_self_intersects"]
    assert q["clean"] and q["flaws"] == ""
    # bent smoothly (a shear and a squash), still closed and clean
    bent = v @ np.array([[1.0, 0.4, 0.0], [0.0, 0.5, 0.0], [0.0, 0.0, 1.2]]).T
    q = A.asset_quality(bent, f, v, v, n_samples=500)
    assert q["closed"] and q["clean"]


def test_two_interpenetrating_boxes_self_intersect_before_deformation():
    v, f = _concat(_box([0.0, 0.0, 0.0]), _box([0.5, 0.3, 0.2]))
    own = A.template_state(v, f)
    assert own == {"template_closed": True, "template_self_intersects": True}
    q = A.asset_quality(v, f, v, v, n_samples=500)
    assert q["self_intersects"] and q["template_self_intersects"] and q["closed"]
    assert not q["clean"] and q["flaws"] == "self-intersects (so does its template)"
    # moved apart by the deformation, the asset no longer intersects: clean, whatever its template was
    apart = v.copy()
    apart[8:] += [2.0, 0.0, 0.0]
    q = A.asset_quality(apart, f, v, v, n_samples=500, template=own)
    assert not q["self_intersects"] and q["template_self_intersects"] and q["clean"]
    # boxes apart from the start are a clean template
    assert A.template_state(apart, f) == {"template_closed": True, "template_self_intersects": False}


def test_an_open_template_is_not_the_deformations_fault(sphere):
    v, f = sphere
    holed = f[1:]  # one face removed: a hole, two ends of three edges unpaired
    assert not A.closed_surface(holed)
    q = A.asset_quality(v * 1.1, holed, v, v, n_samples=500)
    assert not q["closed"] and not q["template_closed"] and q["clean"]
    assert q["flaws"] == "open (its template is open)"


def test_a_collapsed_face_opens_a_closed_asset(sphere):
    v, f = sphere
    moved = v.copy()
    a, b, c = f[10]
    moved[c] = 0.5 * (v[a] + v[b])
    q = A.asset_quality(moved, f, v, v, n_samples=500)
    assert q["template_closed"] and not q["closed"] and not q["clean"]
    assert "open (collapsed faces)" in q["flaws"].split("; ")  # (its vertex on the edge touches the neighbour)


def test_closed_surface_needs_every_edge_twice_and_consistent_winding(sphere):
    v, f = sphere
    assert A.closed_surface(f)
    flipped = f.copy()
    flipped[0] = flipped[0, ::-1]  # one face wound the other way
    assert not A.closed_surface(flipped)
    assert not A.closed_surface(np.vstack([f, f[:1]]))  # a face twice: its edges used three times
    soup_v = v[f].reshape(-1, 3)  # split vertices: open as stored, closed once welded by position
    soup_f = np.arange(len(soup_v)).reshape(-1, 3)
    assert not A.closed_surface(soup_f) and A.closed_surface(soup_f, A.weld_ids(soup_v))
    two = _concat(_box([0.0, 0.0, 0.0]), _box([3.0, 0.0, 0.0]))[1]  # two closed parts are closed
    assert A.closed_surface(two)


def test_smallest_local_squeeze_of_known_maps():
    rng = np.random.default_rng(0)
    points = rng.uniform(-0.5, 0.5, (50, 3))
    rot = trimesh.transformations.rotation_matrix(0.7, [1, 1, 0])[:3, :3]
    linear = rot @ np.diag([1.5, 0.25, 2.0])
    assert A.smallest_local_squeeze(lambda x: x @ linear.T + 0.1, points) == pytest.approx(0.25, rel=1e-3)
    assert A.smallest_local_squeeze(lambda x: x, points) == pytest.approx(1.0, rel=1e-3)

    def pinch(x):  # y scaled by 0.1 + x^2: squeezed most (0.1) where x = 0
        return np.stack([x[:, 0], x[:, 1] * (0.1 + x[:, 0] ** 2), x[:, 2]], axis=1)

    got = A.smallest_local_squeeze(pinch, np.array([[0.0, 0.0, 0.0], [0.4, 0.0, 0.0]]))
    assert got == pytest.approx(0.1, rel=1e-2)


# ---------------------------------------------------------------------------------------------------
# Library index


def _row(k, **extra):
    return {
        "asset_id": f"t{k}__g",
        "template": f"t{k}",
        "target": "g",
        "chamfer_l1": 0.01 * k,
        "volume_ratio": float("nan") if k == 2 else 1.0 + k,
        "degenerate_faces": np.int64(k),
        "self_intersects": bool(k % 2),
        "clean": not k % 2,
        "n_vertices": 100 + k,
        "file_ply": f"assets/t{k}__g.ply",
        "file_glb": f"assets/t{k}__g.glb",
        **extra,
    }


def test_library_index_round_trip(tmp_path):
    rows = [_row(k, normal_consistency=0.5 + 0.1 * k) for k in range(4)]
    written = A.write_library_index(tmp_path / "library.csv", rows)
    assert [p.name for p in written] == ["library.csv", "library.parquet"]
    for path in written:
        back = A.read_library_index(path)
        assert len(back) == 4
        assert list(back[0]) == [*A.LIBRARY_COLUMNS, "normal_consistency"]
        for got, want in zip(back, rows, strict=True):
            for key, value in want.items():
                value = value.item() if isinstance(value, np.generic) else value
                assert type(got[key]) is type(value), key
                assert got[key] == value or (np.isnan(value) and np.isnan(got[key])), key


def test_an_index_written_before_the_clean_column_reads_back_unmeasured(tmp_path):
    rows = [_row(k) for k in range(2)]
    A.write_library_index(tmp_path / "library.csv", rows)
    path = tmp_path / "library.csv"
    lines = [line.split(",") for line in path.read_text().splitlines()]
    drop = lines[0].index("clean")
    path.write_text("\n".join(",".join(c for k, c in enumerate(line) if k != drop) for line in lines) + "\n")
    back = A.read_library_index(path)
    assert [r["clean"] for r in back] == [None, None] and [r["template"] for r in back] == ["t0", "t1"]


def test_library_index_empty_and_missing_columns(tmp_path):
    written = A.write_library_index(tmp_path / "lib.csv", [])
    assert [A.read_library_index(p) for p in written] == [[], []]
    bad = _row(0)
    del bad["target"]
    with pytest.raises(ValueError, match="missing \\['target'\\]"):
        A.write_library_index(tmp_path / "lib.csv", [bad])
