"""The Zarr store: records land whole, keys survive, failures are kept (the lock: test_lock.py)."""

import numpy as np
import pytest

from pipeline import store
from pipeline.errors import StoreError
from pipeline.files import TMP_PREFIX
from pipeline.stages import registry  # noqa: F401 - declares the stages' record groups (shapes, ...)


@pytest.fixture
def store_path(tmp_path):
    path = tmp_path / "s.zarr"
    store.init_store(path)
    return path


def test_record_round_trip_and_overwrite(store_path):
    points = np.random.default_rng(0).normal(size=(100, 3)).astype(np.float32)
    store.write_record(
        store_path, "shapes", "a", {"points": points, "empty": np.zeros((0, 3))}, {"key": "k1", "nested": {"x": [1, 2]}}
    )
    arrays, attrs = store.read_record(store_path, "shapes", "a")
    np.testing.assert_array_equal(arrays["points"], points)
    assert arrays["empty"].shape == (0, 3)
    assert attrs == {"key": "k1", "nested": {"x": [1, 2]}}
    store.write_record(store_path, "shapes", "a", {"points": points[:10]}, {"key": "k2"})
    arrays, attrs = store.read_record(store_path, "shapes", "a")
    assert arrays["points"].shape == (10, 3) and list(arrays) == ["points"] and attrs["key"] == "k2"
    assert store.list_records(store_path, "shapes") == {"a": {"key": "k2"}}


def test_half_written_records_are_invisible_and_cleaned(store_path):
    store.write_record(store_path, "shapes", "a", {"x": np.ones(3)}, {"key": "k"})
    # What a task killed mid-write leaves: a temporary group, and a folder without metadata.
    (store_path / "shapes" / f"{TMP_PREFIX}b-1234").mkdir()
    (store_path / "shapes" / "c").mkdir()
    assert set(store.list_records(store_path, "shapes")) == {"a"}
    assert store.clean_temporaries(store_path) == 1
    with pytest.raises(StoreError, match="no record shapes/zz"):
        store.read_record(store_path, "shapes", "zz")


def test_attrs_must_be_json(store_path):
    with pytest.raises(TypeError):
        store.write_record(store_path, "shapes", "a", {}, {"bad": object()})
    assert store.list_records(store_path, "shapes") == {}


def test_failures_are_recorded_per_stage(store_path):
    store.write_failure(store_path, store.FailureRecord("preprocess", "a", "/x/a.obj", "empty mesh", "k"))
    store.write_failure(store_path, store.FailureRecord("train", "b", "b", "diverged", "k"))
    (failure,) = store.list_failures(store_path, "preprocess")
    assert failure.source == "/x/a.obj" and failure.reason == "empty mesh" and failure.time
    assert len(store.list_failures(store_path)) == 2


def test_manifest_in_root_attrs(store_path):
    store.write_manifest(store_path, "preprocess", {"ready": ["a"]})
    store.write_manifest(store_path, "train", {"checkpoint": "c"})
    assert store.read_manifest(store_path, "preprocess") == {"ready": ["a"]}
    assert store.read_manifest(store_path, "absent") == {}


def test_missing_store_is_a_clear_error(tmp_path):
    with pytest.raises(StoreError, match="run the preprocess stage first"):
        store.read_root_attrs(tmp_path / "nothing.zarr")


def test_consolidated_metadata_follows_the_records_at_each_manifest(store_path):
    import zarr

    store.write_record(store_path, "shapes", "a", {"vertices": np.zeros((4, 3), np.float32)}, {"key": "k"})
    store.write_manifest(store_path, "preprocess", {"ready": ["a"]})
    view = zarr.open_consolidated(store_path)
    assert list(view["shapes"].group_keys()) == ["a"]
    assert view["shapes/a/vertices"].metadata.dimension_names == ("vertex", "xyz")
    assert view["shapes/a/vertices"].attrs["frame"] == "normalised"
    store.write_record(store_path, "shapes", "b", {"vertices": np.zeros((2, 3), np.float32)}, {"key": "k"})
    assert list(zarr.open_consolidated(store_path)["shapes"].group_keys()) == ["a"]  # until the stage ends
    store.write_manifest(store_path, "preprocess", {"ready": ["a", "b"]})
    assert sorted(zarr.open_consolidated(store_path)["shapes"].group_keys()) == ["a", "b"]
    stale = store_path.with_name(store_path.name + ".stale")
    assert not stale.exists()
    store.write_manifest(store_path, "train", {"checkpoint": "c"})  # nothing changed: the view is kept as is
    assert store.read_manifest(store_path, "preprocess") == {"ready": ["a", "b"]}
    assert sorted(zarr.open_consolidated(store_path)["shapes"].group_keys()) == ["a", "b"]
    store.remove_record(store_path, "shapes", "b")
    assert stale.exists()


def test_an_edited_stage_group_metadata_is_named_and_rewritten(store_path):
    """A stage group's zarr.json (an empty group, always) edited or unreadable: records are still written,
    `group_problem` names the file, and the stage's end (or init_store) rewrites it (issue 20, finding 1)."""
    import zarr

    store.write_record(store_path, "shapes", "a", {"vertices": np.ones((4, 3), np.float32)}, {"key": "k"})
    group = store_path / "shapes" / "zarr.json"
    group.write_text("{bad")
    assert store.group_problem(store_path, "shapes").startswith(f"{group}: unreadable")
    store.write_record(store_path, "shapes", "b", {"vertices": np.ones((2, 3), np.float32)}, {"key": "k"})
    store.write_manifest(store_path, "preprocess", {"ready": ["a", "b"]})
    assert store.group_problem(store_path, "shapes") is None
    assert sorted(zarr.open_consolidated(store_path)["shapes"].group_keys()) == ["a", "b"]

    group.write_text('{"attributes": {"x": 1}, "zarr_format": 3, "node_type": "array"}')
    assert "edited" in store.group_problem(store_path, "shapes")
    store.init_store(store_path)
    assert store.group_problem(store_path, "shapes") is None and store.consolidated_problem(store_path) is None


def test_a_record_with_unreadable_metadata_does_not_stop_the_stage_end(store_path):
    """A record whose zarr.json is unreadable (its recompute failed, say) made consolidation raise a bare
    JSONDecodeError at the stage's end: the manifest is written, the copy left marked stale."""
    store.write_record(store_path, "shapes", "a", {"vertices": np.ones((4, 3), np.float32)}, {"key": "k"})
    store.write_manifest(store_path, "preprocess", {"ready": ["a"]})
    store.write_record(store_path, "shapes", "b", {"vertices": np.ones((4, 3), np.float32)}, {"key": "k"})
    (store_path / "shapes" / "b" / "zarr.json").write_text("{not json")
    store.write_manifest(store_path, "preprocess", {"ready": ["a"], "failed": ["b"]})
    assert store.read_manifest(store_path, "preprocess")["failed"] == ["b"]
    assert store_path.with_name(store_path.name + ".stale").exists()
    store.remove_record(store_path, "shapes", "b")
    store.write_manifest(store_path, "preprocess", {"ready": ["a"]})
    assert not store_path.with_name(store_path.name + ".stale").exists()


def test_an_edited_manifest_reads_as_none_and_is_named(store_path):
    """The stage manifests (the root's attrs) are metadata too: one edited as valid JSON is not trusted."""
    import json

    store.write_manifest(store_path, "preprocess", {"ready": ["a", "b"]})
    store.write_manifest(store_path, "train", {"checkpoint": "c"})
    root = store_path / "zarr.json"
    document = json.loads(root.read_text())
    document["attributes"]["preprocess"]["ready"] = ["a"]
    root.write_text(json.dumps(document))
    assert store.read_manifest(store_path, "preprocess") == {}  # as if the stage had not run: it runs again
    assert (
        store.manifest_problem(store_path, "preprocess")
        == f"{root}: the preprocess manifest differs from what was written (edited)"
    )
    assert (
        store.read_manifest(store_path, "train") == {"checkpoint": "c"}
        and store.manifest_problem(store_path, "train") is None
    )
    store.write_manifest(store_path, "preprocess", {"ready": ["a", "b"]})
    assert store.read_manifest(store_path, "preprocess") == {"ready": ["a", "b"]}

    document = json.loads(root.read_text())
    del document["attributes"][store.MANIFEST_DIGESTS]  # a store of an older version: accepted as it is
    document["attributes"]["preprocess"]["ready"] = ["a"]
    root.write_text(json.dumps(document))
    assert store.read_manifest(store_path, "preprocess") == {"ready": ["a"]}


def test_a_file_in_the_place_of_a_record_is_replaced_and_leaves_nothing_behind(store_path):
    (store_path / "shapes" / "a").write_text("not a record")
    (store_path / "shapes" / f"{TMP_PREFIX}b-1234").write_text("left by a killed writer")
    assert store.list_records(store_path, "shapes") == {}
    store.write_record(store_path, "shapes", "a", {"x": np.ones(3)}, {"key": "k"})
    assert store.clean_temporaries(store_path) == 1
    assert sorted(p.name for p in (store_path / "shapes").iterdir()) == ["a", "zarr.json"]
    (store_path / "shapes" / "c").write_text("x")
    store.remove_record(store_path, "shapes", "c")
    assert not (store_path / "shapes" / "c").exists()


@pytest.mark.parametrize("copy", [5, "x", {"metadata": 5}, {"metadata": {"shapes/a": 3}}])
def test_a_consolidated_copy_edited_out_of_shape_is_named_and_rewritten(store_path, copy):
    import json

    store.write_record(store_path, "shapes", "a", {"x": np.ones(3)}, {"key": "k"})
    store.write_manifest(store_path, "preprocess", {})
    document = json.loads((store_path / "zarr.json").read_text())
    document["consolidated_metadata"] = copy
    (store_path / "zarr.json").write_text(json.dumps(document))
    assert str(store_path / "zarr.json") in store.consolidated_problem(store_path)
    store.write_manifest(store_path, "preprocess", {})
    assert store.consolidated_problem(store_path) is None


def test_a_record_whose_attributes_are_not_a_mapping_is_unreadable_not_a_crash(store_path):
    import json

    store.write_record(store_path, "shapes", "a", {"x": np.ones(3)}, {"key": "k"})
    meta = store_path / "shapes" / "a" / "zarr.json"
    meta.write_text(json.dumps({**json.loads(meta.read_text()), "attributes": ["key", "k"]}))
    assert store.list_records(store_path, "shapes") == {}  # as absent: its stage writes it anew
    assert (
        store.record_problem(store_path, "shapes", "a")
        == f"{meta}: record metadata unreadable (its attributes are not a mapping)"
    )


def test_a_consolidation_killed_half_way_leaves_the_copy_known_to_lag(store_path):
    """kill -9 after the stale marker went but before the copy was written: the copy lags the records and
    is not damage; the next stage's end rewrites it."""
    store.write_record(store_path, "shapes", "a", {"x": np.ones(3)}, {"key": "k"})
    store.write_manifest(store_path, "preprocess", {})
    store.write_record(store_path, "shapes", "a", {"x": np.zeros(3)}, {"key": "k2"})
    store_path.with_name(store_path.name + ".stale").unlink()  # what consolidate does first ...
    store_path.with_name(store_path.name + ".consolidating").touch()  # ... after it marks that it began
    assert store.consolidated_problem(store_path) is None
    store.write_manifest(store_path, "preprocess", {})
    assert store.consolidated_problem(store_path) is None
    assert not store_path.with_name(store_path.name + ".consolidating").exists()
    assert store.read_record(store_path, "shapes", "a")[1]["key"] == "k2"


def test_the_manifests_are_read_without_the_consolidated_tree_after_them(store_path, monkeypatch):
    """Issue 23: the root's attributes come first and are parsed alone; the whole tree's consolidated copy
    after them (100+ MB at 4,000 shapes) is not read. A root written otherwise is read whole."""
    import json

    for name in "ab":
        store.write_record(store_path, "shapes", name, {"x": np.ones(3)}, {"key": name})
    store.write_manifest(store_path, "preprocess", {"ready": ["a", "b"], "note": "é ✓"})
    root = store_path / "zarr.json"
    document = json.loads(root.read_text())
    assert list(document)[0] == "attributes" and "shapes/a/x" in document["consolidated_metadata"]["metadata"]
    monkeypatch.setattr(store, "ROOT_READ_BYTES", 64)  # the attributes span several reads
    assert store.read_root_attrs(store_path) == document["attributes"]
    # the consolidated copy after them made unparseable: never read, so the manifests still are
    text = root.read_text()
    cut = text.index('"consolidated_metadata"')
    root.write_text(text[:cut] + '"consolidated_metadata": {not json')
    assert store.read_manifest(store_path, "preprocess")["note"] == "é ✓"
    root.write_text(json.dumps({"zarr_format": 3, "node_type": "group", **{"attributes": document["attributes"]}}))
    assert store.read_root_attrs(store_path) == document["attributes"]  # not first: the whole document


def test_the_consolidated_copy_is_what_zarr_writes(store_path):
    """`tree_metadata` reads the nodes' files instead of zarr's pass (a tenth of its cost at 4,000 shapes):
    the same listing, entry for entry, temporaries left out."""
    import json
    import warnings

    import zarr

    for name in "ab":
        arrays = {"vertices": np.ones((4, 3), np.float32), "faces": np.zeros((2, 3), np.int32)}
        store.write_record(store_path, "shapes", name, arrays, {"key": name})
    store.write_record(store_path, "canonical", "a", {"surface_canonical": np.ones((5, 3))}, {"key": "c"})
    (store_path / "shapes" / f"{TMP_PREFIX}c-1").mkdir()
    (store_path / "shapes" / f"{TMP_PREFIX}c-1" / "zarr.json").write_text("{half")
    store.restore_groups(store_path)  # as `consolidate` does first: the groups' own zarr.json
    ours = store.tree_metadata(store_path)
    (store_path / "shapes" / f"{TMP_PREFIX}c-1" / "zarr.json").unlink()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        zarr.consolidate_metadata(str(store_path))
    theirs = json.loads((store_path / "zarr.json").read_text())["consolidated_metadata"]["metadata"]
    assert ours == theirs and "shapes/b/faces" in ours and "canonical/a/surface_canonical" in ours
