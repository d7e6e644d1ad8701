"""The report stage: what the page shows, from the store, and its cache key."""

from __future__ import annotations

import pytest

from pipeline.records import read_manifest
from pipeline.report import render_report_html
from pipeline.stages import report

pytestmark = pytest.mark.usefixtures("torch_one_thread")
STAGES = ("preprocess", "train", "canonicalize", "correspond", "assets")


def test_report_data_from_a_store(tiny_space):
    from flows.registry import load_catalog

    catalog = load_catalog(tiny_space / "data_catalog.yaml", "tiny")
    manifests = {stage: read_manifest(catalog.store_path, stage) for stage in STAGES}
    data = report.build_report_data(catalog, manifests, {"train": {"did_work": True}})
    rows = {row["stage"]: row for row in data.run_info["stages"]}
    assert rows["preprocess"]["items ready"] == 4 and rows["correspond"]["state"] == "not run"
    assert data.run_info["this run"] == {"train": "did work"}
    assert data.latents_2d.shape == (4, 2) and len(data.images) == 4 and not data.assets
    assert all(path.is_file() for _, path in data.images)
    assert "chair_0001" in render_report_html(data)
    key = report.report_key(catalog, manifests)
    assert key == report.report_key(catalog, manifests)
    catalog.layout.sms_table.write_text("| a | b |\n|---|---|\n| 1 | 2 |\n")
    assert report.report_key(catalog, manifests) != key  # an embedded table changed: the page is redone
    catalog.layout.sms_table.unlink()
