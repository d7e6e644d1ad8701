"""The report stage: what the page shows, from the store, and its cache key."""

from __future__ import annotations

import dataclasses
import os

import pytest

from flows.registry import pipeline_stages
from pipeline.records import ModelManifest, ReportManifest, read_manifest
from pipeline.report import data_folder, render_report_html
from pipeline.stages import assets, report
from pipeline.stages.base import run_items
from pipeline.verify import verify_catalog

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


def test_correspondence_error_is_shown_when_the_file_exists(tiny_space, tmp_path):
    """Issue 11 writes 05_reports/<catalog>/correspondence.json for catalogs with ground truth; the report
    shows its table and curves as soon as it exists (here a hand-made one)."""
    import json

    from flows.registry import load_catalog

    catalog = load_catalog(tiny_space / "data_catalog.yaml", "tiny")
    manifests = {stage: read_manifest(catalog.store_path, stage) for stage in STAGES}
    assert report.correspondence_error_markdown(catalog) is None
    key = report.report_key(catalog, manifests)
    curve = {"threshold": [0.0, 0.1, 0.2], "share": [0.0, 0.8, 1.0]}
    record = {
        "canonical": {"mean_error": 0.031, "within": {"0.02": 0.4, "0.05": 0.8, "0.1": 0.97}, "curve": curve},
        "original": {"mean_error": 0.072, "within": {"0.02": 0.2, "0.05": 0.5, "0.1": 0.8}},
    }
    catalog.layout.correspondence_error.parent.mkdir(parents=True, exist_ok=True)
    catalog.layout.correspondence_error.write_text(json.dumps(record))
    try:
        assert report.report_key(catalog, manifests) != key  # the page is redone when the file appears
        markdown = report.correspondence_error_markdown(catalog)
        assert "| canonical | 0.0310 | 0.400 | 0.800 | 0.970 |" in markdown and "within 5%" in markdown
        data = report.build_report_data(catalog, manifests)
        assert data.correspondence_error == record
        page = render_report_html(data)
        assert "Correspondence error against ground truth" in page and 'id="corr-error"' in page
        assert "correspondence error (JSON)" in dict(data.links)
    finally:
        catalog.layout.correspondence_error.unlink()


def _manifests(catalog):
    return {stage: read_manifest(catalog.store_path, stage) for stage in pipeline_stages() if stage != report.STAGE}


def _page(catalog):
    """Write the page if it is not current (as the report flow does); returns why it was written, or None."""
    manifests = _manifests(catalog)
    key = report.report_key(catalog, manifests)
    why = report.page_problem(catalog, ReportManifest.read(catalog.store_path), key)
    if why is not None:
        report.write_page(catalog, manifests, key).write(catalog.store_path)
    return why


def test_a_damaged_page_or_rendering_is_rewritten_and_a_stray_one_removed(copy_space):
    catalog = copy_space
    page, renderings = catalog.layout.report_page, catalog.layout.rendering("x").parent
    assert _page(catalog) == f"{page}: not written yet" and _page(catalog) is None
    written = page.read_bytes()
    page.write_bytes(written.replace(b"<html", b"<HTML", 1))  # same size, other bytes
    problem = f"{page}: checksum mismatch (the file's bytes changed)"
    assert verify_catalog(catalog).damaged == {"(report)": problem}  # verify names it too
    assert _page(catalog) == problem and verify_catalog(catalog).ok
    rendering = sorted(renderings.iterdir())[0]
    rendering.unlink()
    (renderings / "canonical_gone.png").write_bytes(b"a shape no longer shown")
    assert _page(catalog) == f"{rendering}: file missing"
    assert rendering.is_file() and not (renderings / "canonical_gone.png").exists()
    assert _page(catalog) is None


def test_the_page_never_links_an_asset_file_that_is_not_there(copy_space):
    model = ModelManifest.current(copy_space.store_path, "tiny")
    cfg = dataclasses.replace(copy_space.config("assets"), top_k=1, formats=("ply",), full_resolution=False)
    catalog = dataclasses.replace(copy_space, settings={**copy_space.settings, "assets": cfg})
    items, context = assets.plan(catalog, model)
    assets.finish(catalog, run_items(assets.PAIRS, catalog.store_path, items, context), 0.0)
    assert _page(catalog) is not None
    gone = catalog.layout.asset_file(items[0].data[1], items[0].id, "ply")
    href = os.path.relpath(gone, catalog.layout.report_page.parent)
    rows = data_folder(catalog.layout.report_page) / "rows_0000.js"  # the asset table's rows, beside the page
    assert href in rows.read_text()
    gone.unlink()
    assert _page(catalog) == "what it shows changed"
    assert href not in rows.read_text() and items[0].id in rows.read_text()  # its row stays, its link goes
    # the data files are the page's files: in its ledger, checked with it, rewritten when damaged
    ledger = ReportManifest.read(catalog.store_path).files
    assert os.path.relpath(rows, catalog.layout.reports) in ledger and any(k.endswith(".js") for k in ledger)
    rows.write_text(rows.read_text().replace(items[0].id, "X" * len(items[0].id)))
    changed = f"{rows}: checksum mismatch (the file's bytes changed)"
    assert verify_catalog(catalog).damaged["(report)"] == changed  # (the asset whose file went is damage too)
    assert _page(catalog) == changed and "(report)" not in verify_catalog(catalog).damaged
