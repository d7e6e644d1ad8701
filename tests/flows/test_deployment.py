"""The project's prefect.yaml on a real Prefect server: deploy, start a process worker, run a deployment.

Exactly what the README tells a user to do, on loopback: create the work pool, `prefect --no-prompt
deploy --all` from the project root, `prefect worker start --pool ...` in the background, then
`prefect deployment run 'shapeflow-pipeline/on-demand' --param ... --watch` on a tiny catalog, twice at
once: the second run waits for the catalog's concurrency slot, then completes (with nothing left to do).
The worker runs without the project's runtime settings in its environment: the flow runs get them from
prefect.yaml's job_variables.env. The server is the session's (tests/conftest.py, stopped by PID there);
the worker is stopped here by its PID and its whole process group (the flow-run processes and their Dask
workers) is checked to be gone.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from flows.environment import QUIET_ENV
from flows.registry import load_catalog
from flows.server import stop_process
from pipeline import store
from tests.conftest import TINY_SECTIONS

pytestmark = [pytest.mark.server, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
FLOW = "shapeflow-pipeline"
# The test suite's tiny sections (tests/conftest.py), a little larger where a deployment's run shows it.
TINY_STAGES = {
    "preprocess": {**TINY_SECTIONS["preprocess"], "n_occupancy": 4096},
    "train": {"train": {**TINY_SECTIONS["train"]["train"], "steps": 5, "checkpoint_every": 5}},
    "correspond": {**TINY_SECTIONS["correspond"], "n_templates": 1},
    "assets": {**TINY_SECTIONS["assets"], "top_k": 1, "quality_samples": 1000},
}


def write_tiny_catalog(tmp_path: Path, name: str = "tiny", count: int = 3, **overrides) -> Path:
    """A procedural catalog of `count` chairs with tiny stage settings; returns the catalog file."""
    entry = {"source": {"kind": "procedural", "family": "chair", "count": count, "seed": 0}, **TINY_STAGES, **overrides}
    path = tmp_path / "data_catalog.yaml"
    path.write_text(yaml.safe_dump({"data_root": "data", "catalogs": {name: entry}}))
    return path


def live_group_members(pgid: int) -> list[str]:
    """Processes of process group `pgid` that are still alive (zombies count as gone), from /proc."""
    alive = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
        except OSError:
            continue
        # pid (comm) state ppid pgrp ...: comm may contain spaces, so split after its closing parenthesis
        fields = text[text.rindex(")") + 2 :].split()
        if int(fields[2]) == pgid and fields[0] not in ("Z", "X"):
            alive.append(f"{stat.parent.name} {text[text.index('(') : text.rindex(')') + 1]}")
    return alive


def process_alive(pid: int) -> bool:
    """Whether `pid` is a running process (a zombie awaiting its parent's wait counts as gone)."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return text[text.rindex(")") + 2 :].split()[0] not in ("Z", "X")


def start_background(
    args: list[str], log: Path, env: dict[str, str] | None = None, cwd: Path = ROOT
) -> subprocess.Popen:
    """Start a command in its own process group (its PID is the group id), output to `log`."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        # An ignored SIGINT is inherited (a `cmd &` of a shell script without job control ignores it), and
        # a Prefect worker then hangs on SIGTERM: it turns SIGTERM into a SIGINT to itself (measured).
        # A Python handler here is reset to the default in the child instead.
        signal.signal(signal.SIGINT, signal.default_int_handler)
    with open(log, "ab") as out:
        return subprocess.Popen(
            args,
            stdout=out,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=env or dict(os.environ),
            cwd=cwd,
            start_new_session=True,
        )


def stop_and_assert_gone(process: subprocess.Popen, timeout_s: float = 30.0) -> float:
    """SIGTERM the process group we started (by PID), assert it and its children are gone; returns seconds."""
    started = time.perf_counter()
    stop_process(process, timeout_s=timeout_s)
    assert process.poll() is not None
    assert process.returncode != -signal.SIGKILL, f"pid {process.pid} ignored SIGTERM for {timeout_s:.0f} s"
    deadline = time.monotonic() + 15
    while (alive := live_group_members(process.pid)) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not alive, f"still running after stopping pid {process.pid}: {alive}"
    return time.perf_counter() - started


def cli(*args: str, timeout: float = 120, check: bool = True) -> subprocess.CompletedProcess:
    """Run the `prefect` command from the project root (where prefect.yaml lies)."""
    result = subprocess.run(
        [str(BIN / "prefect"), *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=dict(os.environ),
        stdin=subprocess.DEVNULL,
    )
    if check:
        assert result.returncode == 0, f"prefect {' '.join(args)}:\n{result.stdout}\n{result.stderr}"
    return result


def test_prefect_yaml_declares_the_two_deployments():
    config = yaml.safe_load((ROOT / "prefect.yaml").read_text())
    deployments = {d["name"]: d for d in config["deployments"]}
    assert set(deployments) == {"nightly-demo", "on-demand"}
    nightly = deployments["nightly-demo"]
    assert nightly["schedules"][0]["cron"] == "0 3 * * *" and nightly["parameters"]["catalog_name"] == "demo"
    assert not config.get("push")  # local code: nothing is uploaded anywhere
    # every parameter named in prefect.yaml is a parameter of the flow (the server enforces the schema)
    from flows.pipeline import pipeline_flow

    for deployment in deployments.values():
        # a module path, not flows/pipeline.py: a file entrypoint puts flows/ first on sys.path, and
        # flows/pipeline.py then shadows the `pipeline` package (measured: ImportError in the flow run)
        assert deployment["entrypoint"] == "flows.pipeline:pipeline_flow"
        assert set(deployment["parameters"]) <= set(pipeline_flow.parameters.properties)
        assert deployment["parameters"]["show_progress"] is False
        # every flow run gets the runtime settings the CLI sets for itself
        assert deployment["work_pool"]["job_variables"]["env"] == QUIET_ENV


def test_deploy_worker_and_run_on_a_tiny_catalog(tmp_path, prefect_server):
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import DeploymentFilter, DeploymentFilterId, LogFilter, LogFilterFlowRunId

    config = yaml.safe_load((ROOT / "prefect.yaml").read_text())
    (pool,) = {d["work_pool"]["name"] for d in config["deployments"]}
    cli("work-pool", "create", pool, "--type", "process", "--overwrite")
    cli("--no-prompt", "deploy", "--all")

    with get_client(sync_client=True) as client:
        nightly = client.read_deployment_by_name(f"{FLOW}/nightly-demo")
        on_demand = client.read_deployment_by_name(f"{FLOW}/on-demand")
        assert [s.schedule.cron for s in nightly.schedules] == ["0 3 * * *"]
        assert nightly.work_pool_name == on_demand.work_pool_name == pool
        # the pull step runs each flow from the project root, resolved when deploying
        assert on_demand.pull_steps == [{"prefect.deployments.steps.set_working_directory": {"directory": str(ROOT)}}]
        # no 03:00 run of the real `demo` catalog may ever reach this test's worker
        client.delete_deployment(nightly.id)

    assert on_demand.job_variables["env"]["OMP_WAIT_POLICY"] == "PASSIVE"
    catalog_file = write_tiny_catalog(tmp_path)
    env = {k: v for k, v in os.environ.items() if k not in QUIET_ENV} | {"PREFECT_WORKER_QUERY_SECONDS": "1"}
    worker = start_background(
        [
            str(BIN / "prefect"),
            "worker",
            "start",
            "--pool",
            pool,
            "--type",
            "process",
            "--name",
            "shapeflow-test-worker",
            "--limit",
            "2",
        ],
        tmp_path / "worker.log",
        env,
    )
    params = ["--param", "catalog_name=tiny", "--param", f"catalog_file={catalog_file}", "--param", "workers=1"]
    command = [
        str(BIN / "prefect"),
        "deployment",
        "run",
        f"{FLOW}/on-demand",
        *params,
        "--watch",
        "--watch-timeout",
        "400",
    ]
    runs: list[subprocess.Popen] = []
    try:
        started = time.perf_counter()
        runs += [start_background(command, tmp_path / f"run{k}.log") for k in range(2)]  # two at once
        codes = [r.wait(timeout=420) for r in runs]
        seconds = time.perf_counter() - started
        worker_log = (tmp_path / "worker.log").read_text()
        outputs = "\n".join((tmp_path / f"run{k}.log").read_text() for k in range(2))
        assert codes == [0, 0], f"{outputs}\nworker log:\n{worker_log[-4000:]}"
        assert worker.poll() is None, worker_log[-4000:]
    finally:
        for r in runs:
            stop_process(r)
        stopped = stop_and_assert_gone(worker)
    print(f"two deployment runs, submitted to both completed: {seconds:.1f} s; worker stopped in {stopped:.1f} s")

    with get_client(sync_client=True) as client:
        flow_runs = client.read_flow_runs(
            deployment_filter=DeploymentFilter(id=DeploymentFilterId(any_=[on_demand.id]))
        )
        assert len(flow_runs) == 2 and all(r.state.is_completed() for r in flow_runs), [r.state for r in flow_runs]
        waited = [
            r
            for r in flow_runs
            if any(
                "holds its slot" in log.message or "slot taken after waiting" in log.message
                for log in client.read_logs(LogFilter(flow_run_id=LogFilterFlowRunId(any_=[r.id])))
            )
        ]
    assert len(waited) == 1  # one of them queued behind the other
    for flow_run in flow_runs:
        # the flow-run process the worker started (in a session of its own, with its LocalCluster) is gone too
        flow_pid = int(str(flow_run.infrastructure_pid).rsplit(":", 1)[-1])
        assert not process_alive(flow_pid) and not live_group_members(flow_pid)
        assert flow_run.deployment_id == on_demand.id and flow_run.work_pool_name == pool
        assert flow_run.parameters["catalog_name"] == "tiny" and flow_run.parameters["workers"] == 1

    catalog = load_catalog(catalog_file, "tiny")
    shapes = {f"chair_{i:04d}" for i in range(3)}
    assert set(store.read_manifest(catalog.store_path, "preprocess")["ready"]) == shapes
    assert store.read_manifest(catalog.store_path, "train")["checkpoint"]
    assert set(store.read_manifest(catalog.store_path, "canonicalize")["ready"]) == shapes
    assert set(store.list_records(catalog.store_path, "canonical")) == shapes
    assert (catalog.layout.report_page).is_file()
    first, second = sorted(
        (json.loads(p.read_text()) for p in catalog.layout.runs.glob("*.json")), key=lambda r: r["window"][0]
    )
    assert first["stages"] == ["preprocess", "train", "canonicalize", "correspond", "assets", "report"]
    assert all(first["did_work"].values()) and not any(second["did_work"].values())
    assert second["window"][0] >= first["window"][1]  # the second held the catalog only after the first
    assert first["environment"]["OMP_WAIT_POLICY"] == "PASSIVE"  # from prefect.yaml's job_variables.env


def test_a_busy_catalog_slot_is_waited_for_or_refused(prefect_server):
    import threading

    from flows.runtime import catalog_slot
    from pipeline.errors import StoreError

    got = []

    def second():
        with catalog_slot("slot-test"):
            got.append(time.monotonic())

    with catalog_slot("slot-test"):
        with pytest.raises(StoreError, match="another run holds its Prefect concurrency slot"):
            with catalog_slot("slot-test", wait=False):
                pass
        waiter = threading.Thread(target=second, daemon=True)
        waiter.start()
        time.sleep(3)
        assert not got  # queued behind the holder
        released = time.monotonic()
    # Prefect polls a busy slot with a growing backoff: on a loaded machine the waiter may take a minute or
    # more to notice the release (seen: over 60 s with five processes sharing 2 cores).
    waiter.join(timeout=300)
    assert got and got[0] >= released
