"""The stage registry: the one list the pipeline flow, the CLI and `status` read; the catalog checked
before any server starts."""

from __future__ import annotations

from pathlib import Path

import pytest

from flows import cli
from flows.registry import BY_NAME, PIPELINE, SECTIONS, load_catalog, load_catalog_file, parse_stages
from pipeline.errors import CatalogError, ConfigError
from tests.conftest import write_tiny_catalog

ROOT = Path(__file__).resolve().parents[2]


def test_project_catalog_parses_and_demo_is_procedural():
    catalogs = load_catalog_file(ROOT / "data_catalog.yaml")
    demo = catalogs["demo"]
    assert demo.source["kind"] == "procedural" and demo.store_path.name == "demo.zarr"
    assert {"seat", "back", "leg"} <= set(demo.label_names)
    assert demo.config("assets").top_k == 3 and demo.config("train").train == {"steps": 600}
    shapes = demo.list_shapes()
    assert len(shapes) == demo.source["count"] == len({s.shape_id for s in shapes})


def test_the_stage_list_is_written_once():
    assert PIPELINE == ("preprocess", "train", "canonicalize", "correspond", "assets", "report")
    assert parse_stages("train,preprocess") == ["preprocess", "train"] and parse_stages(None) == list(PIPELINE)
    with pytest.raises(CatalogError, match="unknown stage"):
        parse_stages("preprocess,canonicalise")
    commands = set(cli.build_parser()._subparsers._group_actions[0].choices)
    assert set(BY_NAME) <= commands and set(SECTIONS) <= set(BY_NAME)
    assert "canonicalize" not in SECTIONS  # it has no options: a `canonicalize:` section is refused


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["run", "tiny", "--preset", "huge"], "unknown preset 'huge'"),
        (["train", "tiny", "--preset", "huge"], "unknown preset 'huge'"),
        (["run", "tiny", "--stages", "preprocess,nope"], "unknown stage"),
        (["reconstruct", "tiny", "--top-k", "0"], "top_k must be >= 1"),
        (["assets", "other"], "no catalog named 'other'"),
    ],
)
def test_bad_options_are_refused_before_any_server_starts(tmp_path, monkeypatch, capsys, argv, message):
    import flows.runtime

    def no_server():
        raise AssertionError("a server was started before the options were checked")

    monkeypatch.setattr(flows.runtime, "prefect_api", no_server)
    catalog_file = write_tiny_catalog(tmp_path)
    assert cli.main([*argv, "--catalog-file", str(catalog_file)]) == 2
    assert message in capsys.readouterr().err


def test_a_typo_in_a_late_stage_is_found_before_the_first(tmp_path):
    with pytest.raises(ConfigError, match=r"catalog 'tiny'\.assets: unknown key"):
        load_catalog(write_tiny_catalog(tmp_path, assets={"topk": 2}), "tiny")
