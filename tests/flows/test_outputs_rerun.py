"""Asset and report files are records (issue 20, finding 3), through the pipeline flow on a real Prefect
server and Dask cluster: a deleted A__to__T.ply and an altered report.html are rebuilt by the next run (not
"up to date"), and after a source is edited no asset of its old version is left beside the new ones."""

from __future__ import annotations

from pathlib import Path

import pytest

from flows.pipeline import pipeline_flow
from flows.registry import load_catalog
from pipeline import store
from pipeline.assets import read_library_index
from pipeline.verify import verify_catalog
from tests.flows.catalogs import write_chair, write_folder_catalog
from tests.flows.test_faults import TRAIN

pytestmark = [pytest.mark.server, pytest.mark.slow]


def test_deleted_altered_and_outdated_output_files(tmp_path, dask_cluster):
    catalog_file, folder = write_folder_catalog(
        tmp_path,
        4,
        train=TRAIN,
        correspond={"n_templates": 1, "sms_pairs": 4, "sms_points": 256},
        assets={"top_k": 2, "formats": ["ply"], "quality_samples": 500, "full_resolution": False, "remesh_edge": 0.05},
    )
    catalog = load_catalog(catalog_file, "chairs")

    def run():
        return pipeline_flow(
            catalog_name="chairs", catalog_file=str(catalog_file), dask_address=dask_cluster, show_progress=False
        )["summaries"]

    run()
    row = read_library_index(catalog.layout.library_index, resolve=True)[0]
    deleted, page = Path(row["file_ply"]), catalog.layout.report_page
    deleted.unlink()
    page.write_bytes(page.read_bytes().replace(b"<html", b"<HTML", 1))
    again = run()
    assert again["assets"]["processed"] == 1 and f"{deleted}: file missing" in again["assets"]["damaged"][0]
    assert deleted.is_file() and again["report"]["written"]
    assert again["report"]["why"] == f"{page}: checksum mismatch (the file's bytes changed)"
    assert verify_catalog(catalog).ok

    write_chair(folder, 7, name="chair1")  # chair1 edited: another shape under the same name
    run()
    rows = read_library_index(catalog.layout.library_index, resolve=True)
    listed = {Path(r["file_ply"]) for r in rows}
    index = {catalog.layout.library_index, catalog.layout.library_index.with_suffix(".parquet")}
    assert {p for p in catalog.layout.assets.rglob("*") if p.is_file()} == listed | index
    assert set(store.list_records(catalog.store_path, "assets")) == {r["asset_id"] for r in rows}
    assert len(rows) == 4 * 2 and verify_catalog(catalog).ok
