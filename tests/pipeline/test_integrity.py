"""Store integrity (issue 12, cases 1, 2, 12): a corpus of damaged stores made here, in memory.

A deleted chunk (it would read back as zeros), a truncated one, a flipped bit: each is found, named by
its file, before its record is trusted; its stage recomputes it and the other shapes are untouched; a
stage that reads a damaged input fails that item alone and retries it once the input is recomputed;
`verify` reports every damaged record and `--repair` leaves the next run to recompute them; a damaged
checkpoint is refused by every stage that uses the model, even when nothing needs recomputing.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from pipeline import store
from pipeline.errors import CheckpointError, DamagedRecordError
from pipeline.records import ModelManifest
from pipeline.stages import canonicalize, preprocess, train
from pipeline.stages.base import run_items
from pipeline.verify import CONSOLIDATED, repair_catalog, verify_catalog

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def chunk_of(catalog, shape_id: str, group: str = "shapes", array: str = "surface_points") -> Path:
    (path,) = [p for p in (catalog.store_path / group / shape_id / array / "c").rglob("*") if p.is_file()]
    return path


def record_ids(catalog, group: str) -> dict[str, int]:
    """{record: inode of its folder}: a record rewritten (recomputed) gets a new folder."""
    return {p.name: p.stat().st_ino for p in (catalog.store_path / group).iterdir() if not p.name.startswith(".")}


def preprocess_in_memory(catalog):
    return preprocess.run_in_memory(catalog)[0]


def canonicalize_in_memory(catalog):
    model = ModelManifest.current(catalog.store_path, "tiny")
    ctx = canonicalize.Context(catalog.store_path, model.checkpoint, model.latent_table, 4096)
    return run_items(canonicalize.SHAPES, catalog.store_path, canonicalize.plan(model), ctx)


def test_every_array_carries_a_checksum_and_every_record_its_file_listing(copy_space):
    meta = json.loads((copy_space.store_path / "shapes" / "chair_0000" / "surface_points" / "zarr.json").read_text())
    assert [codec["name"] for codec in meta["codecs"]][-2:] == ["zstd", "crc32c"]
    attrs = json.loads((copy_space.store_path / "shapes" / "chair_0000" / "zarr.json").read_text())["attributes"]
    assert attrs["_integrity"]["chunks"]["surface_points/c/0/0"] == chunk_of(copy_space, "chair_0000").stat().st_size
    _, plain = store.read_record(copy_space.store_path, "shapes", "chair_0000", ["faces"])
    assert "_integrity" not in plain  # callers see their own attrs


@pytest.mark.parametrize("damage", ["delete", "truncate", "flip"])
def test_a_damaged_chunk_is_named_and_its_shape_alone_recomputed(copy_space, damage):
    """Case 1 (a deleted chunk read back as zeros and preprocess said unchanged) and case 2 (truncated)."""
    catalog, path = copy_space, chunk_of(copy_space, "chair_0001")
    before = record_ids(catalog, "shapes")
    good = store.read_record(catalog.store_path, "shapes", "chair_0001", ["surface_points"])[0]["surface_points"]
    data = path.read_bytes()
    if damage == "delete":
        path.unlink()
    elif damage == "truncate":
        path.write_bytes(data[:-7])
    else:
        path.write_bytes(data[:20] + bytes([data[20] ^ 0x10]) + data[21:])
    with pytest.raises(DamagedRecordError, match=f"shapes/chair_0001 .*{path}"):
        store.read_record(catalog.store_path, "shapes", "chair_0001", ["surface_points"])
    assert str(path) in store.record_problem(catalog.store_path, "shapes", "chair_0001")

    run = preprocess_in_memory(catalog)
    assert [o.id for o in run.outcomes] == ["chair_0001"] and run.outcomes[0].ok
    assert run.damaged and str(path) in run.damaged["chair_0001"]
    after = record_ids(catalog, "shapes")
    assert after.pop("chair_0001") != before.pop("chair_0001")
    assert after == before  # the other shapes untouched
    again = store.read_record(catalog.store_path, "shapes", "chair_0001", ["surface_points"])[0]["surface_points"]
    np.testing.assert_array_equal(again, good)  # the same shape, recomputed: deterministic


def test_a_stage_reading_a_damaged_input_fails_that_item_alone_and_retries_it_after_the_repair(copy_space):
    """Case 2: canonicalize marked every shape of the batch failed with a bare Zstd error."""
    catalog = copy_space
    for sid in list(record_ids(catalog, "canonical")):
        store.remove_record(catalog.store_path, "canonical", sid)
    path = chunk_of(catalog, "chair_0002")
    path.write_bytes(path.read_bytes()[:-5])

    first = canonicalize_in_memory(catalog)
    failed = {o.id: o for o in first.outcomes if not o.ok}
    assert list(failed) == ["chair_0002"] and str(path) in failed["chair_0002"].reason
    (failure,) = store.list_failures(catalog.store_path, "canonicalize")
    assert failure.retry and "damaged record shapes/chair_0002" in failure.reason

    preprocess_in_memory(catalog)  # the owner of the record recomputes it
    second = canonicalize_in_memory(catalog)  # no --retry-failed needed: the failure was its input's
    assert [o.id for o in second.outcomes] == ["chair_0002"] and second.outcomes[0].ok
    assert not store.list_failures(catalog.store_path)


def test_verify_reports_every_damaged_record_and_repair_leaves_them_to_be_recomputed(copy_space):
    catalog = copy_space
    chunk_of(catalog, "chair_0000").unlink()
    canonical = chunk_of(catalog, "chair_0003", "canonical", "vertices_canonical")
    canonical.write_bytes(b"\0" + canonical.read_bytes()[1:])
    (catalog.store_path / "canonical" / "chair_0001" / "zarr.json").write_text("{not json")

    found = verify_catalog(catalog)
    assert set(found.damaged) == {"shapes/chair_0000", "canonical/chair_0003", "canonical/chair_0001"}
    assert "checksum mismatch" in found.damaged["canonical/chair_0003"] and found.model is None
    assert found.checked["shapes"] == 4 and not found.ok

    repair_catalog(catalog, found)
    assert verify_catalog(catalog).ok
    failures = {(f.stage, f.shape_id) for f in store.list_failures(catalog.store_path)}
    assert failures == {("preprocess", "chair_0000"), ("canonicalize", "chair_0003"), ("canonicalize", "chair_0001")}
    assert [o.id for o in preprocess_in_memory(catalog).outcomes] == ["chair_0000"]
    # chair_0000's canonical record was whole and its inputs' keys are the same: not redone
    assert sorted(o.id for o in canonicalize_in_memory(catalog).outcomes) == ["chair_0001", "chair_0003"]
    assert not store.list_failures(catalog.store_path) and verify_catalog(catalog).ok


def test_a_record_without_checksums_is_recomputed_once(copy_space):
    """Records of an older version (no listing) read as before and are rewritten, with checksums, once."""
    meta = copy_space.store_path / "shapes" / "chair_0003" / "zarr.json"
    doc = json.loads(meta.read_text())
    doc["attributes"].pop("_integrity")
    meta.write_text(json.dumps(doc))
    store.read_record(copy_space.store_path, "shapes", "chair_0003")
    assert "chair_0003" in [f.split("/")[1] for f in verify_catalog(copy_space).unchecked]
    assert [o.id for o in preprocess_in_memory(copy_space).outcomes] == ["chair_0003"]
    assert not preprocess_in_memory(copy_space).outcomes


def test_a_truncated_checkpoint_is_refused_by_every_stage_and_trained_anew(copy_space):
    """Case 12: later stages trusted the recorded hash when nothing needed recomputing."""
    model = ModelManifest.current(copy_space.store_path, "tiny")
    checkpoint = Path(model.checkpoint)
    checkpoint.write_bytes(checkpoint.read_bytes()[:-100])
    with pytest.raises(CheckpointError, match=f"checkpoint {checkpoint} is damaged.*shapeflow train tiny"):
        ModelManifest.current(copy_space.store_path, "tiny")
    previous = ModelManifest.read(copy_space.store_path)
    train_cfg, flow_cfg = copy_space.config("train").configs()
    state = train.model_state(previous, train.config_key(train_cfg, flow_cfg), train_cfg.steps)
    assert not state.reusable and not state.resume and "damaged" in state.reason
    assert verify_catalog(copy_space).model.startswith(f"the checkpoint {checkpoint} is damaged")


def edit_metadata(path: Path, old: str, new: str) -> None:
    """What `sed -i s/old/new/` does to a metadata file: still valid JSON, the file named in every report."""
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))
    json.loads(path.read_text())


@pytest.mark.parametrize(
    "old, new",
    [('"data_type": "float32"', '"data_type": "int32"'), ('"endian": "little"', '"endian": "big"')],
    ids=["data_type", "endian"],
)
def test_an_edited_array_metadata_file_is_damage_named_and_recomputed(copy_space, old, new):
    """Issue 20, finding 1: an array's zarr.json edited but valid JSON was trusted (the chunks decoded as
    other numbers, every checksum holding): correspond recomputed from garbage, verify found nothing."""
    catalog = copy_space
    meta = catalog.store_path / "canonical" / "chair_0002" / "vertices_canonical" / "zarr.json"
    good = store.read_record(catalog.store_path, "canonical", "chair_0002")[0]["vertices_canonical"]
    edit_metadata(meta, old, new)

    with pytest.raises(DamagedRecordError, match=f"canonical/chair_0002 .*: {meta}: array metadata differs"):
        store.read_record(catalog.store_path, "canonical", "chair_0002", ["vertices_canonical"])
    problem = store.record_problem(catalog.store_path, "canonical", "chair_0002")
    assert str(meta) in problem and verify_catalog(catalog).damaged == {"canonical/chair_0002": problem}

    run = canonicalize_in_memory(catalog)
    assert [(o.id, o.ok) for o in run.outcomes] == [("chair_0002", True)] and str(meta) in run.damaged["chair_0002"]
    again = store.read_record(catalog.store_path, "canonical", "chair_0002")[0]["vertices_canonical"]
    np.testing.assert_allclose(again, good, atol=1e-5)  # recomputed: the same numbers as before the edit
    assert verify_catalog(catalog).ok


def test_an_edited_shape_or_record_attribute_is_damage(copy_space):
    """A shape edited in an array's metadata (one row fewer), or the record's own attrs (its frame), edited
    as valid JSON: both are named, and preprocess recomputes the record."""
    catalog = copy_space
    arrays, _ = store.read_record(catalog.store_path, "shapes", "chair_0001", ["faces"])
    n = len(arrays["faces"])
    edit_metadata(catalog.store_path / "shapes" / "chair_0001" / "faces" / "zarr.json", f"{n},", f"{n - 1},")
    record_meta = catalog.store_path / "shapes" / "chair_0003" / "zarr.json"
    doc = json.loads(record_meta.read_text())
    doc["attributes"]["frame"]["to_original"][0][0] *= 2
    record_meta.write_text(json.dumps(doc))

    damaged = verify_catalog(catalog).damaged
    assert set(damaged) == {"shapes/chair_0001", "shapes/chair_0003"}
    assert "faces/zarr.json: array metadata differs" in damaged["shapes/chair_0001"]
    edited = "the record's attributes differ from what was written (edited)"
    assert damaged["shapes/chair_0003"] == f"{record_meta}: {edited}"
    with pytest.raises(DamagedRecordError, match="attributes differ"):
        store.read_record(catalog.store_path, "shapes", "chair_0003", ["faces"])
    assert sorted(o.id for o in preprocess_in_memory(catalog).outcomes if o.ok) == ["chair_0001", "chair_0003"]
    assert verify_catalog(catalog).ok


def test_an_edited_entry_of_the_consolidated_metadata_is_named_and_rewritten(copy_space):
    """zarr.open_consolidated returned garbage from an edited entry of the root's consolidated metadata."""
    import zarr

    catalog = copy_space
    root = catalog.store_path / "zarr.json"
    entry = "canonical/chair_0001/vertices_canonical"
    assert store.consolidated_problem(catalog.store_path) is None  # the copy agrees with every file
    doc = json.loads(root.read_text())
    doc["consolidated_metadata"]["metadata"][entry]["data_type"] = "int32"
    root.write_text(json.dumps(doc))

    found = verify_catalog(catalog)
    assert list(found.damaged) == [CONSOLIDATED] and not found.ok
    assert found.damaged[CONSOLIDATED].startswith(f"{root}: the consolidated metadata of {entry} differs")
    store.write_manifest(catalog.store_path, "probe", {})  # what the next stage's end does: rewritten
    assert verify_catalog(catalog).ok
    assert zarr.open_consolidated(catalog.store_path)[entry].dtype == np.float32

    root.write_text(json.dumps(doc))  # and `verify --repair` rewrites it too
    assert repair_catalog(catalog, verify_catalog(catalog)) and verify_catalog(catalog).ok


def test_a_record_of_the_chunks_only_ledger_is_recomputed_once(copy_space):
    """Records written before the ledger covered metadata (version 1: chunks only) read as before; their
    stage recomputes them once, with the full ledger."""
    meta = copy_space.store_path / "shapes" / "chair_0002" / "zarr.json"
    doc = json.loads(meta.read_text())
    ledger = doc["attributes"]["_integrity"]
    doc["attributes"]["_integrity"] = {"arrays": ledger["arrays"], "chunks": ledger["chunks"]}
    meta.write_text(json.dumps(doc))
    store.read_record(copy_space.store_path, "shapes", "chair_0002")
    assert verify_catalog(copy_space).unchecked == ["shapes/chair_0002"]
    assert [o.id for o in preprocess_in_memory(copy_space).outcomes] == ["chair_0002"]
    assert not preprocess_in_memory(copy_space).outcomes and not verify_catalog(copy_space).unchecked


@pytest.mark.parametrize(
    "edit",
    [{"chunks": 5}, {"arrays": "faces"}, {"metadata": []}, {"version": "2"}, {"chunks": {"faces/c/0/0": 1}}],
    ids=["chunks", "arrays", "metadata", "version", "size"],
)
def test_an_edited_ledger_is_damage_not_a_crash(tmp_path, edit):
    """The ledger itself edited (valid JSON, another shape or other figures): named, never a traceback."""
    store_path = tmp_path / "s.zarr"
    store.init_store(store_path)
    store.write_record(store_path, "shapes", "a", {"faces": np.arange(12).reshape(4, 3)}, {"key": "k"})
    meta = store_path / "shapes" / "a" / "zarr.json"
    doc = json.loads(meta.read_text())
    doc["attributes"]["_integrity"].update(edit)
    meta.write_text(json.dumps(doc))
    assert str(meta.parent) in store.record_problem(store_path, "shapes", "a")
    with pytest.raises(DamagedRecordError):
        store.read_record(store_path, "shapes", "a")


def test_an_array_or_chunk_file_the_ledger_does_not_list_is_damage(tmp_path):
    """A chunk of fill values is never written: one added (with a valid checksum) would be read as data;
    an array folder added and asked for by name would be read unchecked."""
    store_path = tmp_path / "s.zarr"
    store.init_store(store_path)
    arrays = {"zeros": np.zeros((4, 3), np.float32), "ones": np.ones((4, 3), np.float32)}
    store.write_record(store_path, "shapes", "a", arrays, {"key": "k"})
    record = store_path / "shapes" / "a"
    assert not (record / "zeros" / "c").exists()  # all fill value: no chunk written
    added = record / "zeros" / "c" / "0" / "0"
    added.parent.mkdir(parents=True)
    added.write_bytes((record / "ones" / "c" / "0" / "0").read_bytes())  # a valid chunk of ones
    assert (
        store.record_problem(store_path, "shapes", "a")
        == f"{added}: a chunk file its record's ledger does not list (added)"
    )
    shutil.rmtree(record / "zeros" / "c")
    assert store.record_problem(store_path, "shapes", "a") is None
    shutil.copytree(record / "ones", record / "extra")
    with pytest.raises(DamagedRecordError, match="an array its record's ledger does not list"):
        store.read_record(store_path, "shapes", "a", ["extra"])
