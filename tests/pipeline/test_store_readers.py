"""The store as other tools read it: xarray opens a record and the whole store, zarr its consolidated
metadata, and the README's statement loads every shape's canonical points as one lazy DataArray."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from pipeline import store

xr = pytest.importorskip("xarray")
zarr = pytest.importorskip("zarr")

README = Path(__file__).resolve().parents[2] / "README.md"


def test_a_record_opens_in_xarray_with_named_axes_units_and_frame(tiny_space):
    from flows.registry import load_catalog

    catalog = load_catalog(tiny_space / "data_catalog.yaml", "tiny")
    ds = xr.open_zarr(catalog.store_path, group="shapes/chair_0001")
    arrays, attrs = store.read_record(catalog.store_path, "shapes", "chair_0001")
    assert ds["vertices"].dims == ("vertex", "xyz") and ds["faces"].dims == ("face", "corner")
    assert ds["surface_points"].dims == ("point", "xyz") and ds["occupancy"].dims == ("query",)
    assert ds.sizes["point"] == len(arrays["surface_points"])
    for name, values in arrays.items():
        np.testing.assert_array_equal(ds[name].values, values)
    assert ds["vertices"].attrs == {"units": "unit-cube length", "frame": "normalised"}
    alone = xr.open_zarr(catalog.store_path, group="shapes/chair_0001", consolidated=False)  # the README's way
    assert alone.identical(ds)  # the same Dataset, its record's files read instead of the whole tree's copy
    # the transform back to the source mesh: original = normalised / scale + center
    to_original = np.asarray(ds.attrs["frame"]["to_original"])
    back = arrays["vertices"] @ to_original[:3, :3].T + to_original[:3, 3]
    np.testing.assert_allclose(back, arrays["vertices"] / attrs["scale"] + np.asarray(attrs["center"]), atol=1e-6)
    canonical = xr.open_zarr(catalog.store_path, group="canonical/chair_0001")
    assert canonical["surface_canonical"].dims == ("point", "xyz")
    assert canonical["surface_canonical"].attrs["frame"] == "canonical"


def test_the_whole_store_opens_from_its_consolidated_metadata(tiny_space):
    from flows.registry import load_catalog

    catalog = load_catalog(tiny_space / "data_catalog.yaml", "tiny")
    root = json.loads((catalog.store_path / "zarr.json").read_text())
    assert root["consolidated_metadata"]["metadata"]  # written when the last stage's manifest was
    consolidated = zarr.open_consolidated(catalog.store_path)
    shapes = sorted(store.list_records(catalog.store_path, "shapes"))
    assert sorted(consolidated["canonical"].group_keys()) == shapes
    assert consolidated["shapes/chair_0002/vertices"].metadata.dimension_names == ("vertex", "xyz")
    tree = xr.open_datatree(catalog.store_path, engine="zarr", chunks={})
    assert sorted(tree["shapes"].children) == shapes
    surface = tree["canonical"]["chair_0002"]["surface_canonical"]
    assert surface.chunks is not None  # lazy: a Dask array until computed
    np.testing.assert_array_equal(
        surface.values, store.read_record(catalog.store_path, "canonical", "chair_0002")[0]["surface_canonical"]
    )
    # the manifests name their files relative to the store's folder
    assert not Path(root["attributes"]["train"]["checkpoint"]).is_absolute()


def test_the_readme_statement_loads_every_canonical_point_as_one_dask_array(tiny_space):
    from flows.registry import load_catalog

    catalog = load_catalog(tiny_space / "data_catalog.yaml", "tiny")
    lines = README.read_text().splitlines()
    (start,) = [k for k, ln in enumerate(lines) if re.match(r"points = xr\.concat\(", ln)]
    end = lines.index(")", start)  # the statement as `ruff format` lays it out, over several lines
    scope = {"xr": xr, "STORE": str(catalog.store_path)}
    exec("\n".join(lines[start : end + 1]), scope)  # noqa: S102 - the documented statement, exactly as printed
    points = scope["points"]
    shapes = sorted(store.list_records(catalog.store_path, "canonical"))
    assert points.dims == ("shape", "point", "xyz") and list(points["shape"].values) == shapes
    assert points.chunks is not None and points.shape == (len(shapes), 1024, 3)
    for k, sid in enumerate(shapes):
        expected = store.read_record(catalog.store_path, "canonical", sid, ["surface_canonical"])[0]
        np.testing.assert_array_equal(points[k].values, expected["surface_canonical"])
