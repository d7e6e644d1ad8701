"""The stage registry: the one list the pipeline flow, the CLI and `status` read; the catalog checked
before any server starts."""

from __future__ import annotations

from pathlib import Path

import pytest

from flows import cli
from flows.registry import by_name, load_catalog, load_catalog_file, parse_stages, pipeline_stages, sections
from pipeline.errors import CatalogError, ConfigError
from tests.conftest import write_tiny_catalog

ROOT = Path(__file__).resolve().parents[2]


def test_project_catalog_parses_and_demo_is_procedural():
    catalogs = load_catalog_file(ROOT / "data_catalog.yaml")
    demo = catalogs["demo"]
    assert demo.source["kind"] == "procedural" and demo.store_path.name == "demo.zarr"
    assert {"seat", "back", "leg"} <= set(demo.label_names)
    assert demo.config("assets").top_k == 3 and demo.config("train").train == {"steps": 3000}
    shapes = demo.list_shapes()
    assert len(shapes) == demo.source["count"] == len({s.shape_id for s in shapes})


def test_the_stage_list_is_written_once():
    assert pipeline_stages() == ("preprocess", "train", "canonicalize", "correspond", "assets", "report")
    assert parse_stages("train,preprocess") == ["preprocess", "train"] and parse_stages(None) == list(pipeline_stages())
    with pytest.raises(CatalogError, match="unknown stage"):
        parse_stages("preprocess,canonicalise")
    commands = set(cli.build_parser()._subparsers._group_actions[0].choices)
    assert set(by_name()) <= commands and set(sections()) <= set(by_name())
    assert "canonicalize" not in sections()  # it has no options: a `canonicalize:` section is refused


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["run", "tiny", "--preset", "huge"], "invalid choice: 'huge' (choose from 'light', 'paper')"),
        (["train", "tiny", "--preset", "huge"], "invalid choice: 'huge'"),
        (["run", "tiny", "--stages", "preprocess,nope"], "unknown stage(s) ['nope']; valid stages are"),
        (["run", "tiny", "--workers", "0"], "--workers: must be >= 1, got 0"),
        (["preprocess", "tiny", "--workers", "two"], "--workers: not an integer"),
        (["interpolate", "--variants", "divergence_free,nope"], "unknown variant(s) ['nope']"),
        (["interpolate", "--frames", "1"], "--frames: must be >= 2"),
        (["reconstruct", "tiny", "--top-k", "0"], "top_k must be >= 1"),
        (["assets", "other"], "no catalog named 'other'"),
        (["train", "tiny", "--world-size", "3"], "batch_pairs 2 is not a multiple of world_size 3"),
        (["run", "tiny", "--world-size", "2", "--gpus", "1"], "world_size 2 is more than gpus 1"),
    ],
)
def test_bad_options_are_refused_before_any_server_starts(tmp_path, monkeypatch, capsys, argv, message):
    import flows.runtime

    def no_server():
        raise AssertionError("a server was started before the options were checked")

    monkeypatch.setattr(flows.runtime, "prefect_api", no_server)
    catalog_file = write_tiny_catalog(tmp_path)
    try:
        code = cli.main([*argv, "--catalog-file", str(catalog_file)])
    except SystemExit as exc:  # argparse's own refusals (usage and the valid values on stderr)
        code = exc.code
    assert code == 2
    assert message in capsys.readouterr().err


def test_version_and_status_as_json(tmp_path, capsys):
    import json

    with pytest.raises(SystemExit) as exited:
        cli.main(["--version"])
    out = capsys.readouterr().out
    assert exited.value.code == 0 and out.startswith("shapeflow ")
    assert "\nfused CPU engine: " in out  # which engine this machine runs, and how it was chosen
    catalog_file, out = write_tiny_catalog(tmp_path), tmp_path / "status.json"
    assert cli.main(["status", "tiny", "--catalog-file", str(catalog_file), "--json", "--summary-json", str(out)]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed == json.loads(out.read_text()) and printed[0]["catalog"] == "tiny" and not printed[0]["exists"]


def test_a_typo_in_a_late_stage_is_found_before_the_first(tmp_path):
    with pytest.raises(ConfigError, match=r"catalog 'tiny'\.assets: unknown key"):
        load_catalog(write_tiny_catalog(tmp_path, assets={"topk": 2}), "tiny")


def test_status_names_the_turned_shapes():
    from flows.status import format_status

    entry = {
        "catalog": "c",
        "store": "s",
        "exists": True,
        "locked_by": None,
        "stages": [],
        "failures": [],
        "alignment": {"aligned": True, "reference": "fig_3", "turned": {"fig_1": "180 deg about y"}},
    }
    assert "alignment: 1 shape(s) turned onto fig_3: fig_1 (180 deg about y)" in format_status([entry])
    entry["alignment"]["aligned"] = False
    assert "1 shape(s) look inconsistently oriented (align off) against fig_3" in format_status([entry])
