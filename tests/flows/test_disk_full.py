"""A full disk (issue 20, finding 4) on a real small filesystem (a 30 MB tmpfs, mounted for the test): the
command stops with one line naming the stage, the path and the space, exits non-zero, leaves no damaged
record, and a rerun after space is freed completes. Skipped where a tmpfs cannot be mounted."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from flows.registry import load_catalog, pipeline_stages
from pipeline.verify import verify_catalog
from tests.flows.catalogs import write_folder_catalog
from tests.flows.test_faults import TRAIN

pytestmark = [pytest.mark.server, pytest.mark.slow]
ROOT = Path(__file__).resolve().parents[2]
MB = 1 << 20


@pytest.fixture
def small_disk(tmp_path):
    disk = tmp_path / "disk"
    disk.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=30m", "tmpfs", str(disk)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here")
    try:
        yield disk
    finally:
        subprocess.run(["umount", "--lazy", str(disk)], check=True)


def fill(disk: Path, leave: int) -> Path:
    """A ballast file that leaves `leave` bytes free on the disk."""
    ballast = disk / "ballast"
    ballast.unlink(missing_ok=True)
    with open(ballast, "wb") as handle:
        os.posix_fallocate(handle.fileno(), 0, shutil.disk_usage(disk).free - leave)
    return ballast


def shapeflow(*args: str, env: dict) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "flows.cli", *args]
    return subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=500)


def one_error_line(result: subprocess.CompletedProcess) -> str:
    errors = [line for line in result.stderr.splitlines() if ": error: " in line]
    assert result.returncode == 2 and len(errors) == 1, result.stderr[-3000:]
    assert "Traceback" not in result.stderr and "Error logging to API" not in result.stderr, result.stderr[:4000]
    return errors[0]


def test_a_full_disk_names_the_stage_and_a_rerun_after_freeing_space_completes(small_disk, prefect_server):
    catalog_file, _ = write_folder_catalog(
        small_disk,
        3,
        train=TRAIN,
        correspond={"n_templates": 1, "sms_pairs": 4, "sms_points": 256},
        assets={"top_k": 1, "formats": ["ply"], "quality_samples": 500, "remesh_edge": 0.05},
    )
    catalog = load_catalog(catalog_file, "chairs")
    run = ["run", "chairs", "--catalog-file", str(catalog_file), "--workers", "1", "--no-progress"]
    own_server = {k: v for k, v in os.environ.items() if k not in ("PREFECT_API_URL", "PREFECT_HOME")}
    own_server["SHAPEFLOW_FUSED"] = "0"

    # Too little space for the Prefect server's database under the data root: refused before it starts.
    ballast = fill(small_disk, 4 * MB)
    line = one_error_line(shapeflow(*run, env=own_server))
    assert f"disk full: the Prefect server cannot write {catalog.layout.prefect_home}: " in line
    assert "MB free there, about 8.0 MB needed; free some space and rerun the same command" in line
    assert not catalog.store_path.exists()

    # Room for the server, not for the whole run (about 10 MB): it fills during a stage.
    fill(small_disk, 9 * MB)
    line = one_error_line(shapeflow(*run, env=own_server))
    stage = line.split("disk full: ", 1)[1].split(" ", 1)[0]
    assert stage in pipeline_stages() and " MB free there, " in line, line
    assert not catalog.store_path.exists() or verify_catalog(catalog).ok  # no half record

    ballast.unlink()
    done = shapeflow(*run, env=own_server)
    assert done.returncode == 0, done.stderr[-3000:]
    assert verify_catalog(catalog).ok and catalog.layout.report_page.is_file()

    # A stage checks its estimated need before it starts (here on the session's server: the data root
    # holds no Prefect database): the assets, with none built, need about 1 MB each and twice for their files.
    shutil.rmtree(catalog.store_path / "assets")
    shutil.rmtree(catalog.layout.assets)
    fill(small_disk, MB)
    line = one_error_line(shapeflow(*run, "--stages", "assets", env=dict(os.environ, SHAPEFLOW_FUSED="0")))
    assert f"disk full: assets cannot write {catalog.store_path.parent}: " in line and "about 6.0 MB needed" in line


def _fill_the_disk(item, state):
    from pipeline.files import atomic_write

    atomic_write(state / f"{item.id}.bin", b"\0" * (64 * MB))  # more than the disk holds


def test_an_item_that_fills_the_disk_stops_its_stage_naming_the_file(small_disk):
    """The item runs in its own process (pipeline.stages.limits) and its failure comes back as text; the
    runner reads the full disk and the file out of it and stops the stage instead of filing the item as
    failed (a reason naming no file names the store)."""
    from flows.runner import _stop_when_disk_full
    from pipeline.errors import DiskFullError
    from pipeline.stages.base import Item, ItemStage, process_items

    catalog = load_catalog(write_folder_catalog(small_disk, 1)[0], "chairs")
    stage = ItemStage(name="fill", group=None, prepare=lambda folder: folder, run=_fill_the_disk)
    outcomes = process_items(stage, [Item("a", "k")], small_disk)
    assert not outcomes[0].ok and "[Errno 28]" in outcomes[0].reason
    with pytest.raises(DiskFullError) as raised:
        _stop_when_disk_full(stage, catalog, outcomes, 2 * MB)
    assert str(raised.value).startswith(f"disk full: fill cannot write {small_disk / 'a.bin'}: ")
    assert str(raised.value).endswith(" MB free there, about 2.0 MB needed; free some space and rerun the same command")


def test_a_full_disk_in_the_flow_is_one_line_naming_the_stage(copy_space, prefect_server, monkeypatch, capsys):
    """A write of the flow itself (here the report page) that finds no space: one line, exit 2."""
    from flows import cli
    from tests.flows.test_cli_integrity import main

    page = copy_space.layout.report_page

    def full(path, data):
        raise OSError(28, "No space left on device", str(path))

    monkeypatch.setattr("pipeline.stages.report.write_report", full)
    catalog_file = str(copy_space.store_path.parents[2] / "data_catalog.yaml")
    code, _, err = main(["report", "tiny", "--catalog-file", catalog_file, "--no-progress"], capsys)
    # the stage's own line when it starts ("shapeflow report tiny: report started"), then the error in one line
    *stage_lines, error = err.splitlines()
    assert code == 2 and "Traceback" not in err, err
    assert all(line.startswith("shapeflow report tiny: report ") for line in stage_lines), err
    assert error.startswith(f"shapeflow report: error: disk full: report cannot write {page}: ")
    assert cli.INTERRUPTED == []
