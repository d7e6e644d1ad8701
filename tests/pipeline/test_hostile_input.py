"""Hostile catalogs and files (issue 12, cases 6, 7, 9, 10, 11): each is handled per shape, or refused
in one line naming the file and the reason; nothing else is lost."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from flows.registry import load_catalog
from pipeline import readers, store
from pipeline.errors import CatalogError, InvalidMeshError
from pipeline.stages import preprocess
from pipeline.stages.preprocess import PreprocessConfig

TETRA = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"
SMALL = {"n_surface": 256, "n_occupancy": 512, "min_faces": 4}


def folder_catalog(tmp_path: Path, files: dict[str, str], **source) -> tuple[Path, Path]:
    folder = tmp_path / "data" / "01_raw" / "mine"
    folder.mkdir(parents=True, exist_ok=True)
    for name, text in files.items():
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / name).write_text(text)
    entry = {"source": {"kind": "directory", "path": "01_raw/mine", **source}, "preprocess": SMALL}
    path = tmp_path / "data_catalog.yaml"
    path.write_text(yaml.safe_dump({"data_root": "data", "catalogs": {"mine": entry}}, allow_unicode=True))
    return path, folder


def preprocess_all(catalog_file: Path):
    catalog = load_catalog(catalog_file, "mine")
    store.init_store(catalog.store_path)
    store.clean_temporaries(catalog.store_path)
    return catalog, preprocess.run_in_memory(catalog)[0]


def test_a_file_named_like_a_temporary_is_a_shape_like_any_other(tmp_path):
    """Case 6: `.tmp-*.obj` files were deleted and redone on every run, never ready, no failure."""
    catalog_file, _ = folder_catalog(tmp_path, {".tmp-a.obj": TETRA, "b.obj": TETRA})
    catalog, first = preprocess_all(catalog_file)
    assert sorted(first.ready) == [".tmp-a", "b"]
    _, second = preprocess_all(catalog_file)
    assert not second.outcomes and sorted(second.ready) == [".tmp-a", "b"]


def test_a_linked_file_out_of_the_data_root_is_refused_and_never_read(tmp_path):
    """Case 7: a link to /etc/hostname inside a catalog folder was followed and read."""
    outside = tmp_path / "secret.obj"
    outside.write_text(TETRA)
    catalog_file, folder = folder_catalog(tmp_path, {"good.obj": TETRA, "inner.obj": TETRA})
    (folder / "leak.obj").symlink_to(outside)
    (folder / "alias.obj").symlink_to(folder / "inner.obj")  # inside the data root: fine
    (folder / "good.json").symlink_to(outside)  # a label file that leaks
    shapes = {s.shape_id: s for s in load_catalog(catalog_file, "mine").list_shapes()}
    assert "outside the data root" in shapes["leak"].refused and not shapes["alias"].refused
    assert "its label file good.json is a link to" in shapes["good"].refused
    _, run = preprocess_all(catalog_file)
    assert sorted(run.ready) == ["alias", "inner"]
    reasons = {f.shape_id: f.reason for f in run.failures}
    assert f"leak.obj: the file leak.obj is a link to {outside}, outside the data root" in reasons["leak"]
    os.chmod(outside, 0)  # even unreadable, a refused link costs nothing: its key never reads it
    assert shapes["leak"].content_hash("x")


def test_ids_stay_distinct_whatever_the_names(tmp_path):
    """Case 9: `a.obj` + `a.ply` refused the whole catalog; `椅子1.obj` and `桌子1.obj` both became `_1`."""
    files = {
        "a.obj": TETRA,
        "a.off": "OFF\n4 4 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 2 1\n3 0 1 3\n3 0 3 2\n3 1 2 3\n",
        "椅子1.obj": TETRA,
        "桌子1.obj": TETRA,
        "x y.obj": TETRA,
        "x_y.obj": TETRA,
        "sub/c.obj": TETRA,
    }
    catalog_file, _ = folder_catalog(tmp_path, files)
    ids = [s.shape_id for s in load_catalog(catalog_file, "mine").list_shapes()]
    assert len(ids) == len(set(ids)) == 7
    assert {"a__obj", "a__off", "椅子1", "桌子1", "sub__c"} <= set(ids)
    assert sum(i.startswith("x_y__") for i in ids) == 2
    assert ids == [s.shape_id for s in load_catalog(catalog_file, "mine").list_shapes()]  # stable
    _, run = preprocess_all(catalog_file)
    assert sorted(run.ready) == sorted(ids) and not run.failures


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"glob": "/etc/*"}, "source.glob: expected a relative glob inside the folder, got '/etc/\\*'"),
        ({"layout": {"store": "02_store/{nope}.zarr"}}, "layout store: '02_store/{nope}.zarr' is not a valid pattern"),
        ({"data_root": "/"}, "data_root / is a file system's root"),
        ({"allow_empty": "yes"}, "allow_empty: expected true or false"),
    ],
)
def test_bad_catalogs_are_one_line_errors(tmp_path, change, message):
    """Case 11: an absolute glob (NotImplementedError), a layout placeholder (KeyError), data_root /."""
    catalog_file, _ = folder_catalog(tmp_path, {"a.obj": TETRA})
    document = yaml.safe_load(catalog_file.read_text())
    source = document["catalogs"]["mine"]["source"]
    for key, value in change.items():
        (source if key in ("glob", "allow_empty") else document)[key] = value
    catalog_file.write_text(yaml.safe_dump(document))
    with pytest.raises(CatalogError, match=message) as info:
        load_catalog(catalog_file, "mine")
    assert "\n" not in str(info.value)


def test_an_empty_folder_is_refused_unless_allowed(tmp_path):
    catalog_file, folder = folder_catalog(tmp_path, {"notes.txt": "no mesh here"})
    with pytest.raises(CatalogError, match=f"no mesh file .* in {folder} matches glob"):
        load_catalog(catalog_file, "mine").list_shapes()
    catalog_file, _ = folder_catalog(tmp_path / "allowed", {}, allow_empty=True)
    assert load_catalog(catalog_file, "mine").list_shapes() == []


def write_faces(path: Path, n_faces: int) -> Path:
    with open(path, "w") as handle:
        handle.write("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
        handle.write("f 1 2 3\n" * n_faces)
    return path


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".off", ".stl"])
def test_faces_are_counted_before_a_parse(tmp_path, suffix, monkeypatch):
    """Case 10: a 200 MB OBJ took 59 s and 4.7 GB before its face limit refused it."""
    path = tmp_path / f"big{suffix}"
    if suffix == ".obj":
        write_faces(path, 300_000)
    elif suffix == ".ply":
        path.write_bytes(
            b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\n"
            b"element face 300000\nproperty list uchar int vertex_indices\nend_header\n" + b"\0" * 64
        )
    elif suffix == ".off":
        path.write_text("OFF\n# a comment\n3 300000 0\n0 0 0\n")
    else:
        path.write_bytes(b"\0" * 80 + (300_000).to_bytes(4, "little") + b"\0" * 50 * 300_000)
    assert readers.count_elements(path)[1] == 300_000

    def never(*_):
        raise AssertionError("parsed although the count refuses it")

    monkeypatch.setitem(readers.READERS, suffix, never)
    started = time.monotonic()
    with pytest.raises(InvalidMeshError, match=f"big{suffix}: mesh is too large \\(300000 faces counted before"):
        readers.read_mesh(path, max_faces=100_000)
    assert time.monotonic() - started < 5


def test_the_face_limit_of_the_catalog_is_applied_before_the_parse(tmp_path):
    path = write_faces(tmp_path / "m.obj", 2000)
    from pipeline.mesh_io import load_mesh_file

    with pytest.raises(InvalidMeshError, match="2000 faces counted before parsing > limit 1000"):
        load_mesh_file(path, max_faces=1000)
    cfg = PreprocessConfig(max_input_faces=1000)
    assert cfg.label_overlap == "first"
    with pytest.raises(Exception, match="label_overlap must be one of"):
        PreprocessConfig(label_overlap="both")
    assert np.asarray(readers.count_elements(path)).tolist() == [3, 2000]
