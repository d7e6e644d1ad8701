"""The preprocess flow on a real Prefect server and Dask cluster: caching by content, failures kept."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
import yaml

from flows.cluster import dask_task_runner
from flows.preprocess import preprocess_flow
from flows.registry import load_catalog
from pipeline import store
from pipeline.files import TMP_PREFIX
from pipeline.shapes.procedural import LABEL_NAMES
from tests.flows.catalogs import SMALL_PREPROCESS as SMALL
from tests.flows.catalogs import write_folder_catalog as write_chairs

pytestmark = [pytest.mark.server, pytest.mark.slow]


def run(catalog_file, name, address, **kwargs):
    runner = dask_task_runner(address=address)
    return preprocess_flow.with_options(task_runner=runner)(
        catalog_name=name, catalog_file=str(catalog_file), chunk_size=2, show_progress=False, **kwargs
    )


def test_cached_incremental_and_failures_recorded(tmp_path, dask_cluster):
    catalog_file, folder = write_chairs(tmp_path, 3)
    (folder / "corrupt.obj").write_bytes(b"\x00\xff garbage \x13" * 50)
    (folder / "nan.obj").write_text("v 0 0 0\nv 1 0 0\nv nan 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n")
    catalog = load_catalog(catalog_file, "chairs")

    first = run(catalog_file, "chairs", dask_cluster)
    assert first["listed"] == 5 and first["processed"] == 3
    failed = {f["shape_id"]: f for f in first["failed"]}
    assert set(failed) == {"corrupt", "nan"}
    assert failed["corrupt"]["source"].endswith("corrupt.obj") and failed["corrupt"]["reason"]
    assert "nan.obj" in failed["nan"]["source"]
    assert set(store.read_manifest(catalog.store_path, "preprocess")["ready"]) == {"chair0", "chair1", "chair2"}

    arrays, attrs = store.read_record(catalog.store_path, "shapes", "chair1")
    assert arrays["surface_points"].shape == (1024, 3) and arrays["occupancy"].shape == (4096,)
    assert set(np.unique(arrays["face_labels"])) <= set(range(len(LABEL_NAMES["chair"])))
    assert attrs["source"].endswith("chair1.ply")

    second = run(catalog_file, "chairs", dask_cluster)
    assert second["attempted"] == 0 and second["skipped"] == 5  # no geometry work at all
    assert {f["shape_id"] for f in second["failed"]} == {"corrupt", "nan"}  # still reported

    mesh = trimesh.load(folder / "chair1.ply", process=False)
    mesh.vertices[:, 1] *= 1.3  # a taller chair: new content under the same name
    mesh.export(folder / "chair1.ply")
    (folder / "chair2.ply").unlink()
    (folder / "chair2.seg").unlink()
    third = run(catalog_file, "chairs", dask_cluster)
    assert third["attempted"] == 1 and third["processed"] == 1
    assert third["gone"] == ["chair2"]
    manifest = store.read_manifest(catalog.store_path, "preprocess")
    assert set(manifest["ready"]) == {"chair0", "chair1"} and manifest["gone"] == ["chair2"]
    assert "chair2" in store.list_records(catalog.store_path, "shapes")  # marked gone, nothing lost

    with pytest.raises(Exception, match="2 shape\\(s\\) failed preprocessing"):
        run(catalog_file, "chairs", dask_cluster, fail_on_error=True)


def test_procedural_catalog_resumes_after_a_kill(tmp_path, dask_cluster):
    catalog_file = tmp_path / "data_catalog.yaml"
    catalog_file.write_text(
        yaml.safe_dump(
            {
                "data_root": "data",
                "catalogs": {
                    "tiny": {
                        "source": {"kind": "procedural", "family": "table", "count": 3, "seed": 1},
                        "preprocess": SMALL,
                    }
                },
            }
        )
    )
    first = run(catalog_file, "tiny", dask_cluster)
    assert first["processed"] == 3 and not first["failed"]
    # A killed run: one record missing, one half-written temporary left behind, no manifest update.
    catalog = load_catalog(catalog_file, "tiny")
    store.remove_record(catalog.store_path, "shapes", "table_0002")
    (catalog.store_path / "shapes" / f"{TMP_PREFIX}table_0002-dead").mkdir()
    resumed = run(catalog_file, "tiny", dask_cluster)
    assert resumed["attempted"] == 1 and resumed["processed"] == 1
    assert not (catalog.store_path / "shapes" / f"{TMP_PREFIX}table_0002-dead").exists()
