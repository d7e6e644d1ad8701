"""The report's cache key after the data root is moved (issue 20, finding 5): the first rerun redid the page,
the key holding the absolute paths of the model's files (and of a failed source) under the old root."""

from __future__ import annotations

import shutil

from flows.registry import PIPELINE, load_catalog
from pipeline import store
from pipeline.records import read_manifest
from pipeline.stages import report


def key_of(catalog) -> str:
    manifests = {stage: read_manifest(catalog.store_path, stage) for stage in PIPELINE if stage != report.STAGE}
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
