"""The command line under issue 12: one lock for every writer (case 3), one-line errors (case 11),
`shapeflow verify [--repair]`, and a step-count change that continues training (case 8)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest
import yaml

from flows import cli
from pipeline import store
from pipeline.lock import read_holder
from tests.flows.test_deployment import BIN, write_tiny_catalog

HOLD = (
    "import sys, time\n"
    "from pipeline.lock import StoreLock\n"
    "with StoreLock(sys.argv[1], owner='shapeflow run tiny'):\n"
    "    print('held', flush=True)\n"
    "    time.sleep(300)\n"
)


def main(argv: list[str], capsys) -> tuple[int, str, str]:
    """`shapeflow ARGV` in this process (its SIGTERM handler and environment restored): (code, stdout, stderr)."""
    handler, environ = signal.getsignal(signal.SIGTERM), dict(os.environ)
    try:
        code = cli.main(argv)
    finally:
        signal.signal(signal.SIGTERM, handler)
        os.environ.clear()
        os.environ.update(environ)
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.fixture
def held(tmp_path):
    """A tiny catalog whose store another process holds the lock of (killed by PID at the end)."""
    catalog_file = write_tiny_catalog(tmp_path)
    store_path = tmp_path / "data" / "02_store" / "tiny.zarr"
    store.init_store(store_path)
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(store_path)], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    yield catalog_file, store_path, holder
    holder.kill()
    holder.wait()


@pytest.mark.parametrize("command", [["preprocess"], ["train"], ["report"], ["run"], ["verify", "--repair"]])
def test_every_writer_is_refused_while_another_holds_the_store(held, command, capsys):
    catalog_file, store_path, holder = held
    (store_path / "shapes" / "x").mkdir()
    (store_path / "shapes" / "x" / "zarr.json").write_text("{damaged")  # something for --repair to do
    code, _, err = main([command[0], "tiny", "--catalog-file", str(catalog_file), *command[1:]], capsys)
    assert code == 2 and err.count("\n") == 1, err
    assert f"held by shapeflow run tiny (pid {holder.pid}" in err and "pass --wait to queue" in err


def test_readers_are_never_blocked(held, capsys):
    catalog_file, _, holder = held
    code, out, _ = main(["status", "tiny", "--catalog-file", str(catalog_file)], capsys)
    assert code == 0 and f"RUNNING: shapeflow run tiny (pid {holder.pid}" in out
    code, out, _ = main(["verify", "tiny", "--catalog-file", str(catalog_file)], capsys)
    assert code == 0 and "0 damaged; no model (not trained yet)" in out


@pytest.mark.server
@pytest.mark.slow
def test_wait_queues_behind_the_holder_and_runs_when_it_dies(held, tmp_path, prefect_server):
    """Case 3: two `preprocess` on one catalog both wrote the store; now the second queues (--wait)."""
    catalog_file, store_path, holder = held
    command = [str(BIN / "shapeflow"), "preprocess", "tiny", "--catalog-file", str(catalog_file), "--workers", "1"]
    command += ["--no-progress", "--wait"]
    waiter = subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL
    )
    try:
        told = waiter.stderr.readline()  # its first words: who it waits for
        time.sleep(1)
        assert waiter.poll() is None and not store.list_records(store_path, "shapes")  # queued, wrote nothing
        os.kill(holder.pid, signal.SIGKILL)  # the holder dies without any cleanup
        out, err = waiter.communicate(timeout=240)
    finally:
        waiter.kill()
        waiter.wait()
    assert waiter.returncode == 0, err[-3000:]
    assert f"held by shapeflow run tiny (pid {holder.pid}" in told and "waiting for it to finish" in told
    assert "3 processed" in out
    assert read_holder(store_path) is None


def test_bad_input_is_one_line_naming_the_file(tmp_path, capsys, monkeypatch):
    """Case 11: tracebacks for a read-only data root and a store path that is a file."""
    catalog_file = write_tiny_catalog(tmp_path)
    store_path = tmp_path / "data" / "02_store" / "tiny.zarr"
    store_path.parent.mkdir(parents=True)
    store_path.write_text("a file where the store should be")
    code, _, err = main(["preprocess", "tiny", "--catalog-file", str(catalog_file)], capsys)
    assert (
        code == 2
        and err
        == f"shapeflow preprocess: error: {store_path} is a file, not a Zarr store folder: "
        "move it away or change the layout\n"
    )
    store_path.unlink()

    def read_only(path, *args, **kwargs):
        raise PermissionError(13, "Permission denied", str(path))

    monkeypatch.setattr("pipeline.lock.os.open", read_only)  # what a read-only data root answers (even root)
    code, _, err = main(["run", "tiny", "--catalog-file", str(catalog_file)], capsys)
    assert code == 2 and err == f"shapeflow run: error: cannot write in {store_path.parent}: Permission denied\n"
    monkeypatch.undo()

    (tmp_path / "data" / "01_raw" / "empty").mkdir(parents=True)
    document = yaml.safe_load(catalog_file.read_text())
    document["catalogs"]["empty"] = {"source": {"kind": "directory", "path": "01_raw/empty"}}
    catalog_file.write_text(yaml.safe_dump(document))
    code, _, err = main(["preprocess", "empty", "--catalog-file", str(catalog_file)], capsys)
    assert code == 2 and err.count("\n") == 1 and "no mesh file" in err and "allow_empty: true" in err


def test_verify_reports_damage_and_repair_leaves_it_to_the_next_run(copy_space, capsys):
    catalog_file = str(copy_space.store_path.parents[2] / "data_catalog.yaml")
    chunk = copy_space.store_path / "shapes" / "chair_0002" / "faces" / "c" / "0" / "0"
    chunk.write_bytes(chunk.read_bytes()[:-3])
    code, out, _ = main(["verify", "tiny", "--catalog-file", catalog_file], capsys)
    assert code == 1 and f"DAMAGED shapes/chair_0002: {chunk}: " in out and "--repair" in out
    code, out, _ = main(["verify", "tiny", "--catalog-file", catalog_file, "--repair"], capsys)
    assert code == 0 and "repaired shapes/chair_0002: removed; the next `shapeflow preprocess tiny`" in out
    code, out, _ = main(["verify", "tiny", "--catalog-file", catalog_file], capsys)
    assert code == 0 and "0 damaged; model ok" in out


@pytest.mark.server
@pytest.mark.slow
def test_a_higher_step_count_continues_training(copy_space, prefect_server, torch_one_thread):
    """Case 8: `shapeflow train small --steps 250` after 200 steps said "up to date: nothing to do"."""
    from flows.train import train_flow

    catalog_file = str(copy_space.store_path.parents[2] / "data_catalog.yaml")

    def train(steps):
        return train_flow(catalog_name="tiny", catalog_file=catalog_file, steps=steps, show_progress=False)

    assert train(4)["note"] == "up to date: nothing to do"  # the space was trained to 4 steps
    first = train(5)
    assert first["trained"] and first["steps"] == 5 and "step count changed (4 -> 5)" in first["reason"]
    more = train(7)
    assert more["trained"] and more["steps"] == 7 and "training continues" in more["reason"]
    assert store.read_manifest(copy_space.store_path, "train")["history"]["resumed_from"] == 5
    assert train(7)["note"] == "up to date: nothing to do"


@pytest.mark.server
@pytest.mark.slow
def test_a_failed_recompute_is_a_failure_in_the_summary_the_exit_code_status_and_verify(
    copy_space, prefect_server, capsys
):
    """Issue 20, finding 2: with its input damaged too, a damaged record's recompute failed, and the run said
    "0 failed" and "DAMAGED, recomputed", exit 0, while status showed a failure and verify the damage."""
    catalog_file = str(copy_space.store_path.parents[2] / "data_catalog.yaml")
    for group, array in (("shapes", "surface_points"), ("canonical", "surface_canonical")):
        chunk = copy_space.store_path / group / "chair_0001" / array / "c" / "0" / "0"
        data = chunk.read_bytes()
        chunk.write_bytes(data[:20] + bytes([data[20] ^ 0x10]) + data[21:])
    argv = ["run", "tiny", "--catalog-file", catalog_file, "--stages", "canonicalize"]
    code, out, err = main(argv, capsys)
    assert code == 0 and "0 computed, 3 up to date, 1 failed" in out and "FAILED chair_0001" in out, (out, err)
    assert "DAMAGED canonicalize chair_0001" in out and "recompute failed" in out and "recomputed" not in out
    code, _, err = main([*argv, "--fail-on-error"], capsys)  # the damaged input is retried, and fails again
    assert code != 0 and "stage canonicalize: 1 item(s) failed" in err
    code, out, _ = main(["status", "tiny", "--catalog-file", catalog_file], capsys)
    assert "failures: 1" in out and "[canonicalize]" in out
    code, out, _ = main(["verify", "tiny", "--catalog-file", catalog_file], capsys)
    assert code == 1 and "DAMAGED canonical/chair_0001" in out and "DAMAGED shapes/chair_0001" in out
