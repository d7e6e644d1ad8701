"""Session fixtures: a real Prefect server and a real Dask cluster on loopback, stopped by PID at the end."""

from __future__ import annotations

import os

import pytest

from flows.environment import apply_quiet_env
from flows.server import start_prefect_server, stop_process

apply_quiet_env()
# The suite runs on the fused CPU engine wherever it supports the configuration (and fails where it cannot
# be built), never on whichever path a timing on a busy machine favoured; tests/shapeflow_model/test_fused.py
# checks the timing guard, the torch path's fallback and their agreement.
os.environ.setdefault("SHAPEFLOW_FUSED", "require")


@pytest.fixture(scope="session")
def prefect_server(tmp_path_factory):
    """A `prefect server start` subprocess on a free loopback port, with its own PREFECT_HOME."""
    from prefect.settings import PREFECT_API_URL, temporary_settings

    home = tmp_path_factory.mktemp("prefect_home")
    os.environ["PREFECT_HOME"] = str(home)
    process, api_url = start_prefect_server(log_path=home / "server.log")
    os.environ["PREFECT_API_URL"] = api_url  # inherited by the Dask workers started below
    try:
        with temporary_settings({PREFECT_API_URL: api_url}):
            yield api_url
    finally:
        os.environ.pop("PREFECT_API_URL", None)
        stop_process(process)
        assert process.poll() is not None


@pytest.fixture(scope="session")
def dask_cluster(prefect_server):
    """A LocalCluster of two single-threaded worker processes; yields its scheduler address."""
    from flows.cluster import dask_cluster as local_cluster

    with local_cluster(n_workers=2) as cluster:
        yield cluster.address()


@pytest.fixture(scope="module")
def torch_one_thread():
    """Tiny networks gain nothing from a second thread, and on a busy shared machine every parallel region
    can stall for a scheduler slice (measured: 10x slower); restored afterwards."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


TINY_SECTIONS = {
    "preprocess": {"n_surface": 1024, "n_occupancy": 2048},
    "train": {
        "train": {
            "steps": 4,
            "batch_pairs": 2,
            "points_per_shape": 128,
            "val_every": 0,
            "val_fraction": 0.0,
            "checkpoint_every": 4,
        }
    },
    "correspond": {"n_templates": 2, "sms_pairs": 4, "sms_points": 256},
    # templates remeshed at 5% of their diagonal (the default 2% is four times the faces: the suite's time)
    "assets": {"top_k": 2, "formats": ["ply"], "quality_samples": 500, "remesh_edge": 0.05},
}


def write_tiny_catalog(folder, count: int = 4, **sections):
    """A procedural catalog `tiny` of `count` chairs with tiny stage settings; returns the catalog file."""
    import yaml

    source = {"kind": "procedural", "family": "chair", "count": count, "seed": 0}
    entry = {"source": source, **TINY_SECTIONS, **sections}
    path = folder / "data_catalog.yaml"
    path.write_text(yaml.safe_dump({"data_root": "data", "catalogs": {"tiny": entry}}))
    return path


@pytest.fixture(scope="session")
def tiny_space(tmp_path_factory):
    """Four chairs preprocessed, a deformation space trained on them (a few steps) and every shape
    canonicalised, in this process through the stages' own functions (no Prefect, no Dask). Tests that
    change it copy its data root first (`copy_space`)."""
    import torch

    from flows.registry import load_catalog
    from pipeline.records import ModelManifest
    from pipeline.stages import canonicalize, preprocess, train
    from pipeline.stages.base import run_items

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("tiny_space")
    catalog = load_catalog(write_tiny_catalog(root), "tiny")
    run, _ = preprocess.run_in_memory(catalog)
    ids = run.ready
    train_cfg, flow_cfg = catalog.config("train").configs()
    points = train.load_surface_points(catalog.store_path, ids)
    result = train.train_space(points, train_cfg, flow_cfg, catalog.layout.model_run("tiny" * 4), resume=False)
    keys = run.keys
    history = train.trained_history(result, train_cfg.steps)
    train.record_model(
        catalog.layout,
        str(result.best_checkpoint),
        result.latents,
        {sid: "train" for sid in ids},
        keys,
        train.config_key(train_cfg, flow_cfg),
        "light",
        history,
    )
    model = ModelManifest.current(catalog.store_path, "tiny")
    context = canonicalize.Context(catalog.store_path, model.checkpoint, model.latent_table, 4096)
    run = run_items(canonicalize.SHAPES, catalog.store_path, canonicalize.plan(model), context)
    canonicalize.finish("tiny", catalog.store_path, model, run, 0.0)
    torch.set_num_threads(threads)
    return root


@pytest.fixture
def copy_space(tiny_space, tmp_path):
    """A private copy of `tiny_space`; returns its catalog (the manifests name their files relative to the
    store, so the copy's point into the copy)."""
    import shutil

    from flows.registry import load_catalog

    shutil.copytree(tiny_space, tmp_path / "space")
    return load_catalog(tmp_path / "space" / "data_catalog.yaml", "tiny")
