"""The whole pipeline on a tiny catalog, on a real Prefect server and Dask cluster.

One module-scoped run is inspected by several tests (canonical round trip, maps, assets, index, what the
Prefect server holds: logs, artifacts, asset materializations; the report; file modes), then the same
catalog is rerun unchanged (no stage works, no cluster is used), grown (the new shape is embedded, not
retrained) and shrunk (the removed shape leaves the outputs).
"""

from __future__ import annotations

import json
import re
import stat
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from flows.pipeline import pipeline_flow
from flows.registry import load_catalog
from pipeline import store
from pipeline.assets import read_asset_glb, read_asset_ply, read_library_index
from pipeline.records import ModelManifest
from pipeline.report import data_folder
from pipeline.report.tables import read_data_script
from tests.flows.catalogs import TINY_TRAIN, write_chair, write_folder_catalog

pytestmark = [pytest.mark.server, pytest.mark.slow]
N_CHAIRS = 6
TOP_K = 2


def run(catalog_file, address):
    return pipeline_flow(
        catalog_name="chairs", catalog_file=str(catalog_file), dask_address=address, show_progress=False
    )


@pytest.fixture(scope="module")
def first_run(tmp_path_factory, dask_cluster):
    tmp_path = tmp_path_factory.mktemp("pipeline")
    catalog_file, folder = write_folder_catalog(
        tmp_path,
        N_CHAIRS,
        train=TINY_TRAIN,
        correspond={"n_templates": 2, "sms_pairs": 10},
        assets={"top_k": TOP_K, "quality_samples": 2000},
    )
    result = run(catalog_file, dask_cluster)
    return {"run": result, "catalog": load_catalog(catalog_file, "chairs"), "file": catalog_file, "folder": folder}


def test_every_stage_ran_and_reported(first_run):
    run_ = first_run["run"]
    assert run_["stages"] == ["preprocess", "train", "canonicalize", "correspond", "assets", "report"]
    assert all(run_["did_work"].values())
    summaries = run_["summaries"]
    assert summaries["train"]["trained"] and summaries["canonicalize"]["processed"] == N_CHAIRS
    assert summaries["report"]["written"]
    assert (first_run["catalog"].layout.report_page).is_file()
    # the Dask dashboard (bokeh) answers at the URL the run printed and logged
    link = run_["dask"]["dashboard"]
    assert link.startswith("http://127.0.0.1:")
    with urllib.request.urlopen(link, timeout=30) as response:
        assert response.status == 200 and b"Dask" in response.read()


def test_canonical_coordinates_come_back_to_the_original(first_run):
    from shapeflow_model import deform_many, load_model

    catalog = first_run["catalog"]
    model, latents, _ = load_model(ModelManifest.read(catalog.store_path).checkpoint)
    for sid in ("chair0", "chair3"):
        shape, _ = store.read_record(catalog.store_path, "shapes", sid, ["vertices"])
        canonical, attrs = store.read_record(catalog.store_path, "canonical", sid, ["vertices_canonical"])
        (back,) = deform_many(model, [canonical["vertices_canonical"]], [latents[sid].numpy()], "from_hub")
        np.testing.assert_allclose(back, shape["vertices"], atol=1e-4)
        assert attrs["round_trip_max"] < 1e-4
        # the flow really moved the shape: canonical coordinates differ from the original ones
        assert np.abs(canonical["vertices_canonical"] - shape["vertices"]).max() > 1e-3


def test_correspondence_maps_are_valid_and_a_template_maps_to_itself(first_run):
    catalog = first_run["catalog"]
    templates = first_run["run"]["summaries"]["correspond"]["templates"]
    assert len(templates) == 2
    sizes = {t: len(store.read_record(catalog.store_path, "shapes", t, ["vertices"])[0]["vertices"]) for t in templates}
    for sid in store.read_manifest(catalog.store_path, "correspond")["ready"]:
        maps, attrs = store.read_record(catalog.store_path, "correspondence", sid)
        assert attrs["templates"] == templates
        for t in templates:
            index = maps[f"{t}__vertex_index"]
            assert index.min() >= 0 and index.max() < sizes[t]
            assert (maps[f"{t}__vertex_distance"] >= 0).all()
            if sid == t:  # psi_tt is the identity map (up to coincident vertices) with zero distance
                canonical = store.read_record(catalog.store_path, "canonical", t)[0]["vertices_canonical"]
                np.testing.assert_array_equal(canonical[index], canonical)
                assert (index == np.arange(sizes[t])).mean() > 0.95
                assert maps[f"{t}__vertex_distance"].max() == 0
    sms = first_run["run"]["summaries"]["correspond"]["sms"]
    assert 0 < sms["baseline"]["mean"] <= 1 and 0 < sms["canonical"]["mean"] <= 1


def test_asset_files_reopen_and_the_index_lists_every_asset(first_run):
    catalog = first_run["catalog"]
    rows = read_library_index(catalog.layout.library_index, resolve=True)
    assert len(rows) == N_CHAIRS * TOP_K
    assert {r["target"] for r in rows} == {f"chair{i}" for i in range(N_CHAIRS)}
    # an asset deforms its template's mesh as prepared (remeshed, the default; else kept, saying why): its record
    assert all(r["template_mesh"] == "remeshed" or "remesh refused" in r["template_note"] for r in rows)
    row = next(r for r in rows if r["template_mesh"] == "remeshed")
    template, _ = store.read_record(catalog.store_path, "templates", row["template"], ["vertices", "faces"])
    ply = read_asset_ply(row["file_ply"])
    glb = read_asset_glb(row["file_glb"])
    n = len(template["vertices"])
    assert len(ply["vertices"]) == n and len(glb["vertices"]) == n
    np.testing.assert_array_equal(ply["faces"], template["faces"])
    for key in ("canonical", "label", "target_vertex"):
        assert len(ply[key]) == n
    target_n = len(store.read_record(catalog.store_path, "shapes", row["target"], ["vertices"])[0]["vertices"])
    assert ply["target_vertex"].min() >= 0 and ply["target_vertex"].max() < target_n
    np.testing.assert_allclose(glb["canonical"], ply["canonical"], atol=1e-6)
    assert np.isfinite(row["chamfer_l1"]) and row["volume_ratio"] > 0


def test_the_prefect_server_holds_logs_artifacts_and_asset_lineage(first_run):
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterKey, LogFilter, LogFilterTextSearch
    from prefect.events.filters import EventFilter, EventNameFilter, EventResourceFilter
    from prefect.events.worker import EventsWorker
    from prefect.logging.handlers import APILogWorker

    from flows.observe import asset_key

    APILogWorker.drain_all(timeout=15)
    EventsWorker.drain_all(timeout=15)
    catalog = first_run["catalog"]
    with get_client(sync_client=True) as client:
        keys = ["sms-chairs", "asset-quality-chairs", "report-chairs", "training-chairs"]
        artifacts = client.read_artifacts(artifact_filter=ArtifactFilter(key=ArtifactFilterKey(any_=keys)))
        # the latest of each key: other modules' runs of a catalog also named "chairs" came before this one's
        by_key = {a.key: a for a in sorted(artifacts, key=lambda a: a.created)}
        assert set(by_key) == set(keys)
        assert "Semantic Matching Score" in by_key["sms-chairs"].data
        assert len(json.loads(by_key["asset-quality-chairs"].data)) == N_CHAIRS * TOP_K  # a row per asset
        assert "(file://" in by_key["report-chairs"].data and "report.html" in by_key["report-chairs"].data
        assert by_key["training-chairs"].type == "progress" and by_key["training-chairs"].data == 100.0
        logs = client.read_logs(LogFilter(text=LogFilterTextSearch(query="canonicalize chairs")), limit=50)
        assert any("round trip" in log.message for log in logs)  # the stage's summary, in its run log
        store, library = catalog.store_path, catalog.layout.assets
        model = Path(ModelManifest.read(store).checkpoint).parent
        expected = {
            asset_key(p)
            for p in (
                store / "shapes",
                model,
                store / "canonical",
                store / "correspondence",
                library,
                catalog.layout.report_page,
            )
        }
        mine = EventResourceFilter(id_prefix=[asset_key(catalog.store_path.parents[1])])  # this test's data root
        done = EventNameFilter(name=["prefect.asset.materialization.succeeded"])
        deadline = time.monotonic() + 30  # the server persists events in batches, a few seconds later
        while (
            not expected
            <= set(
                materialized := {
                    e.resource.id: e
                    for e in client.read_events(EventFilter(event=done, resource=mine), limit=50).events
                }
            )
            and time.monotonic() < deadline
        ):
            time.sleep(1)
    assert expected <= set(materialized)
    upstream = {r.id for r in materialized[asset_key(library)].related if r.role == "asset"}
    assert upstream == {asset_key(store / "canonical"), asset_key(model)}  # the lineage edges


def test_the_report_shows_every_asset_and_every_file_is_readable_by_others(first_run):
    catalog = first_run["catalog"]
    page = catalog.layout.report_page.read_text()
    rows = [
        row
        for path in sorted(data_folder(catalog.layout.report_page).glob("rows_*.js"))
        for row in read_data_script(path.read_text(), str(path))[1]["rows"]
    ]
    assert len(rows) == N_CHAIRS * TOP_K and all(row["view"] is not None for row in rows)  # each with its view
    assert f"{N_CHAIRS * TOP_K} assets (template deformed into target), " in page
    assert re.search(r"\d+ shapes beside a template \(correspondence\)", page)
    data_root = catalog.layout.store.parents[1]
    modes = {p: stat.S_IMODE(p.stat().st_mode) for p in data_root.rglob("*") if p.is_file()}
    unreadable = sorted(str(p.relative_to(data_root)) for p, mode in modes.items() if mode & 0o044 != 0o044)
    assert not unreadable and any(p.suffix == ".pt" for p in modes)  # checkpoints included


def test_rerun_is_a_no_op_then_new_shapes_are_embedded_and_removed_ones_leave(first_run, dask_cluster):
    catalog, catalog_file, folder = first_run["catalog"], first_run["file"], first_run["folder"]
    again = run(catalog_file, dask_cluster)
    assert not any(again["did_work"].values()), again["did_work"]
    assert first_run["run"]["dask"]["started"] and not again["dask"]["started"]  # no work, no cluster

    write_chair(folder, 11, name="newchair")  # one of 7: under the default retrain share of 25%
    grown = run(catalog_file, dask_cluster)
    train = grown["summaries"]["train"]
    assert not train["trained"] and train["embedded"] == ["newchair"]
    assert grown["summaries"]["preprocess"]["processed"] == 1
    assert grown["summaries"]["canonicalize"]["processed"] == 1
    rows = read_library_index(catalog.layout.library_index)
    assert len(rows) == (N_CHAIRS + 1) * TOP_K and "newchair" in {r["target"] for r in rows}

    (folder / "chair2.ply").unlink()
    shrunk = run(catalog_file, dask_cluster)
    assert shrunk["summaries"]["preprocess"]["gone"] == ["chair2"]
    assert "chair2" not in store.read_manifest(catalog.store_path, "train")["shapes"]
    rows = read_library_index(catalog.layout.library_index)
    assert len(rows) == N_CHAIRS * TOP_K
    assert all("chair2" not in (r["template"], r["target"]) for r in rows)
