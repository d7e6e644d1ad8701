"""data_catalog.yaml: valid files parse to the right paths and shapes; every malformed one names the entry."""

from pathlib import Path

import pytest
import yaml

from pipeline.catalog import load_catalog, load_catalog_file
from pipeline.errors import CatalogError


def write_catalog(tmp_path: Path, document: dict) -> Path:
    path = tmp_path / "data_catalog.yaml"
    path.write_text(yaml.safe_dump(document))
    return path


def directory_catalog(tmp_path: Path, **source) -> Path:
    return write_catalog(
        tmp_path,
        {
            "data_root": "data",
            "catalogs": {
                "mine": {
                    "source": {"kind": "directory", "path": "01_raw/mine", **source},
                    "label_names": ["seat", "back"],
                }
            },
        },
    )


def test_directory_source_lists_meshes_with_labels(tmp_path):
    folder = tmp_path / "data" / "01_raw" / "mine"
    (folder / "sub").mkdir(parents=True)
    for name in ("a.obj", "b.ply", "sub/c.off", "notes.txt", "a.seg"):
        (folder / name).write_text("x")
    catalog = load_catalog(directory_catalog(tmp_path), "mine")
    shapes = catalog.list_shapes()
    assert [s.shape_id for s in shapes] == ["a", "b", "sub__c"]
    assert shapes[0].label_path == folder / "a.seg"
    assert shapes[1].label_path is None
    assert catalog.layout.store == (tmp_path / "data" / "02_store" / "mine.zarr").resolve()


def test_content_hash_follows_bytes_not_path(tmp_path):
    folder = tmp_path / "data" / "01_raw" / "mine"
    folder.mkdir(parents=True)
    (folder / "a.obj").write_text("v 0 0 0\n")
    (folder / "b.obj").write_text("v 0 0 0\n")
    catalog = load_catalog(directory_catalog(tmp_path), "mine")
    a, b = catalog.list_shapes()
    assert a.content_hash("cfg") == b.content_hash("cfg")
    assert a.content_hash("cfg") != a.content_hash("other cfg")
    (folder / "b.obj").write_text("v 0 0 1\n")
    assert a.content_hash("cfg") != b.content_hash("cfg")


@pytest.mark.parametrize(
    ("document", "message"),
    [
        (
            {"catalogs": {"x": {"source": {"kind": "procedural", "family": "chair", "count": 2}}}, "bogus": 1},
            "unknown key",
        ),
        (
            {"catalogs": {"x": {"source": {"kind": "procedural", "family": "chair", "count": 2}, "colour": 1}}},
            "catalog 'x': unknown key",
        ),
        ({"catalogs": {"x": {"source": {"kind": "ftp"}}}}, "catalog 'x'.source.kind"),
        ({"catalogs": {"x": {"source": {"kind": "procedural", "family": "chair", "count": -3}}}}, "source.count"),
        (
            {"catalogs": {"x": {"source": {"kind": "procedural", "family": "sofa", "count": 3}}}},
            "unknown procedural family 'sofa'",
        ),
        ({"catalogs": {"x": {"source": {"kind": "directory", "path": "../../etc"}}}}, "escapes the data root"),
        ({"catalogs": {"x": {"source": {"kind": "directory", "path": "p", "labels": "maybe"}}}}, "source.labels"),
        ({"catalogs": {"x": {}}}, "a 'source' is required"),
        ({"catalogs": {}}, "no catalogs"),
        ({"catalogs": ["x"]}, "expected a mapping"),
        (
            {
                "catalogs": {
                    "x": {"source": {"kind": "procedural", "family": "chair", "count": 1}, "label_names": ["a", "a"]}
                }
            },
            "names repeat",
        ),
        (
            {
                "layout": {"store": "../../outside/{catalog}.zarr"},
                "catalogs": {"x": {"source": {"kind": "procedural", "family": "chair", "count": 1}}},
            },
            "escapes the data root",
        ),
    ],
)
def test_malformed_catalogs_are_refused_with_the_entry_named(tmp_path, document, message):
    with pytest.raises(CatalogError, match=message):
        load_catalog_file(write_catalog(tmp_path, document))


def test_missing_folder_unknown_name_and_bad_yaml(tmp_path):
    path = directory_catalog(tmp_path)
    with pytest.raises(CatalogError, match="source folder .* does not exist"):
        load_catalog(path, "mine").list_shapes()
    with pytest.raises(CatalogError, match="no catalog named 'nope'; defined: \\['mine'\\]"):
        load_catalog(path, "nope")
    bad = tmp_path / "bad.yaml"
    bad.write_text("catalogs: {x: [unclosed\n")
    with pytest.raises(CatalogError, match="cannot be read"):
        load_catalog_file(bad)
    with pytest.raises(CatalogError, match="does not exist"):
        load_catalog_file(tmp_path / "absent.yaml")


# ---------------------------------------------------------------------------------------------------
# Stage sections: validated when the catalog is read, unknown ones refused; one parse per content


def procedural(**entry) -> dict:
    return {"catalogs": {"x": {"source": {"kind": "procedural", "family": "chair", "count": 2}, **entry}}}


def test_sections_are_validated_on_load_and_unknown_ones_refused(tmp_path):
    from pipeline.errors import ConfigError
    from pipeline.stages.assets import AssetsConfig

    sections = {"assets": AssetsConfig}
    catalog = load_catalog(write_catalog(tmp_path, procedural(assets={"top_k": 4})), "x", sections)
    assert catalog.config("assets") == AssetsConfig(top_k=4)
    with pytest.raises(ConfigError, match=r"catalog 'x'\.assets: unknown key\(s\) \['top_kk'\]"):
        load_catalog(write_catalog(tmp_path, procedural(assets={"top_kk": 4})), "x", sections)
    with pytest.raises(ConfigError, match=r"catalog 'x'\.assets: top_k must be an integer"):
        load_catalog(write_catalog(tmp_path, procedural(assets={"top_k": "four"})), "x", sections)
    with pytest.raises(CatalogError, match=r"catalog 'x': unknown key\(s\) \['canonicalize'\]"):
        load_catalog(write_catalog(tmp_path, procedural(canonicalize={"chunk_points": 8})), "x", sections)


def test_a_file_is_parsed_once_per_content(tmp_path, monkeypatch):
    calls = []
    real = yaml.safe_load
    monkeypatch.setattr(yaml, "safe_load", lambda text: calls.append(1) or real(text))
    path = write_catalog(tmp_path, procedural(description="one"))
    first = load_catalog(path, "x")
    assert load_catalog(path, "x") is first and load_catalog_file(path)["x"] is first and len(calls) == 1
    write_catalog(tmp_path, procedural(description="two"))
    assert load_catalog(path, "x").description == "two" and len(calls) == 2
