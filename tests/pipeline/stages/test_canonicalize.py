"""The canonicalize stage: shapes at the hub and back, in memory."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline import store
from pipeline.records import CanonicalManifest, ModelManifest
from pipeline.stages import canonicalize

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def test_untrained_flow_keeps_shapes_and_comes_back():
    from shapeflow_model import Deformer, FlowConfig

    model = Deformer(FlowConfig(latent_size=4, widths=(8, 8)), generator=torch.Generator().manual_seed(0))
    rng = np.random.default_rng(0)
    cloud = [rng.uniform(-0.5, 0.5, (n, 3)).astype(np.float32) for n in (300, 50) * 3]
    shapes = [canonicalize.ShapeSamples(cloud[2 * k], cloud[2 * k + 1]) for k in range(3)]
    latents = [rng.normal(0, 0.1, 4).astype(np.float32) for _ in range(3)]
    out = canonicalize.canonicalize_shapes(model, shapes, latents)
    for canonical in out:
        assert canonical.surface_canonical.shape == (300, 3) and canonical.vertices_canonical.shape == (50, 3)
        assert canonical.round_trip_max < 1e-3
    # a zero latent is the hub itself: the shape does not move
    (hub,) = canonicalize.canonicalize_shapes(model, shapes[:1], [np.zeros(4, np.float32)])
    np.testing.assert_allclose(hub.surface_canonical, shapes[0].surface_points, atol=1e-6)


def test_every_shape_of_the_space_is_canonical(tiny_space):
    from flows.registry import load_catalog

    catalog = load_catalog(tiny_space / "data_catalog.yaml", "tiny")
    model = ModelManifest.current(catalog.store_path, "tiny")
    manifest = CanonicalManifest.read(catalog.store_path)
    assert sorted(manifest.ready) == sorted(model.shapes) and manifest.keys == canonicalize.canonical_keys(model)
    arrays, attrs = store.read_record(catalog.store_path, "canonical", "chair_0002")
    assert attrs["key"] == manifest.keys["chair_0002"] and attrs["round_trip_max"] < 1e-3
    assert np.isfinite(arrays["vertices_canonical"]).all()
