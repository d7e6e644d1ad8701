"""The report's cache key after the data root is moved (issue 20, finding 5): the first rerun redid the page,
the key holding the absolute paths of the model's files (and of a failed source) under the old root."""

from __future__ import annotations

import shutil

from flows.registry import load_catalog, pipeline_stages
from pipeline import store
from pipeline.records import read_manifest
from pipeline.stages import report


def key_of(catalog) -> str:
    manifests = {
        stage: read_manifest(catalog.store_path, stage) for stage in pipeline_stages() if stage != report.STAGE
    }
    return report.report_key(catalog, manifests)


def test_the_report_key_does_not_change_when_the_data_root_is_moved(copy_space, tmp_path):
    source = copy_space.layout.root / "01_raw" / "broken.obj"
    reason = f"{source}: file is empty"
    failure = store.FailureRecord("preprocess", "broken", str(source), reason, "k", time="2026-01-01T00:00:00")
    store.write_failure(copy_space.store_path, failure)
    before = key_of(copy_space)
    folder = copy_space.layout.root.parent
    moved = shutil.move(folder, tmp_path / "elsewhere" / "renamed")
    catalog = load_catalog(f"{moved}/data_catalog.yaml", "tiny")
    assert catalog.layout.root != copy_space.layout.root
    assert key_of(catalog) == before

    store.write_failure(catalog.store_path, store.FailureRecord("preprocess", "other", "other", "bad", "k"))
    assert key_of(catalog) != before  # what the page shows still changes it


def test_a_moved_file_catalog_redoes_nothing_and_keeps_its_report_key(tmp_path):
    """A catalog of mesh files (one of them corrupt: its failure names its file) moved whole: preprocess
    finds every record current and the failure known, and the report's key is the one before the move."""
    from pipeline.stages import preprocess
    from tests.flows.catalogs import write_folder_catalog

    catalog_file, folder = write_folder_catalog(tmp_path / "before", 2)
    (folder / "corrupt.obj").write_bytes(b"\x00\xff not a mesh \x13" * 40)
    catalog = load_catalog(catalog_file, "chairs")
    run, _ = preprocess.run_in_memory(catalog)
    assert sorted(run.ready) == ["chair0", "chair1"] and [f.shape_id for f in run.failures] == ["corrupt"]
    before = key_of(catalog)
    moved = load_catalog(shutil.move(tmp_path / "before", tmp_path / "after") / "data_catalog.yaml", "chairs")
    again, _ = preprocess.run_in_memory(moved)
    assert not again.outcomes and sorted(again.ready) == ["chair0", "chair1"]
    assert key_of(moved) == before
