"""Data-parallel training (shapeflow_model.distributed, its collectives, and pipeline.data_parallel.launch):
2 gloo ranks on the CPU, one thread each, launched by torchrun, reach one process's losses with the same
global batch and seed, on the fused engine, on the torch path and with a curl field in direct mode, with the
recipe's priors and schedule; a resume continues them on both ranks; rank 0's errors come back as
themselves; every process started is gone afterwards (checked by PID), also when the launching process is
killed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.data_parallel import launch
from shapeflow_model import (
    CheckpointError,
    ConfigError,
    FlowConfig,
    TrainConfig,
    TrainingError,
    fused,
    load_points,
    read_checkpoint,
    save_points,
    train_deformation_space,
)
from shapeflow_model._impl.collectives import SINGLE, Shard
from tests.shapeflow_model.conftest import family, small_train

pytestmark = [pytest.mark.usefixtures("torch_one_thread"), pytest.mark.slow]

# Widths a multiple of 16 and rk4: the fused C engine (the CPU default) runs every leg.
FLOW = FlowConfig(latent_size=4, widths=(16,), solver="rk4", steps=2)
RTOL = 1e-5  # float rounding: each rank sums its share, DDP the shares
# The training recipe's knobs, on: the hub prior (the network called for the pair and its hub leg at once),
# the latent prior, warm-up and cosine schedule.
RECIPE = dict(hub_displacement_weight=0.1, latent_reg=0.01, lr_schedule="cosine", warmup_steps=1)


def config(**kw) -> TrainConfig:
    return small_train(**{"steps": 4, "batch_pairs": 4, "checkpoint_every": 2, "val_fraction": 0.25, **kw})


def proc_stat(pid: int) -> tuple[str, int] | None:
    """(state, parent pid) of a process from /proc, None when there is none."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2 :].split()  # comm may hold spaces: split after its parenthesis
    return fields[0], int(fields[1])


def alive(pid: int) -> bool:
    stat = proc_stat(pid)
    return stat is not None and stat[0] not in ("Z", "X")  # a zombie awaiting its reaper counts as gone


def children(pid: int) -> list[int]:
    return [
        int(p.name) for p in Path("/proc").iterdir() if p.name.isdigit() and (proc_stat(int(p.name)) or "00")[1] == pid
    ]


def assert_gone(result) -> None:
    """torchrun's agent and both ranks have exited by the time `launch` returns."""
    pids = [result.extra["agent_pid"], *result.extra["pids"]]
    assert len(set(pids)) == 3 and os.getpid() not in pids
    assert not [pid for pid in pids if alive(pid)]


def assert_same_run(ranks, one) -> None:
    np.testing.assert_allclose(ranks.loss_history, one.loss_history, rtol=RTOL)
    assert [v["step"] for v in ranks.val_history] == [v["step"] for v in one.val_history]
    for a, b in zip(ranks.val_history, one.val_history, strict=True):
        np.testing.assert_allclose([a["chamfer"], a["identity"]], [b["chamfer"], b["identity"]], rtol=1e-4)
    for sid in one.latents:
        np.testing.assert_allclose(ranks.latents[sid], one.latents[sid], rtol=1e-4, atol=1e-6)
    net_a = read_checkpoint(ranks.last_checkpoint)["model"]
    net_b = read_checkpoint(one.last_checkpoint)["model"]
    for key, value in net_b.items():
        torch.testing.assert_close(net_a[key], value, rtol=1e-4, atol=1e-6)


@pytest.fixture(scope="module")
def shapes():
    return family(8, 128)


def test_two_gloo_ranks_reach_one_process_losses_and_resume(tmp_path, shapes, monkeypatch):
    cfg = config()
    monkeypatch.setenv("SHAPEFLOW_FUSED", "require")  # the fused engine here and in the ranks, never timed out
    assert fused.supports(FLOW, torch.zeros(1, 1, 3), True)
    one = train_deformation_space(shapes, cfg, FLOW, tmp_path / "one", resume=False)
    # 2 ranks train the first 2 steps, then a new launch resumes both ranks from last.pt for the rest.
    steps = []
    first = launch(shapes, config(steps=2), FLOW, tmp_path / "two", 2, progress=lambda *a: steps.append(a))
    assert_gone(first)
    assert first.extra["world_size"] == 2 and first.extra["backend"] == "gloo" and first.steps_done == 2
    assert [s[0] for s in steps] == [1, 2] and steps[-1][2] == first.val_history[-1]["ratio"]  # rank 0's progress
    np.testing.assert_allclose(first.loss_history, one.loss_history[:2], rtol=RTOL)
    rest = launch(shapes, cfg, FLOW, tmp_path / "two", 2, resume=True)
    assert_gone(rest)
    assert rest.resumed_from == 2 and rest.steps_done == 4
    assert_same_run(rest, one)
    assert sorted(p.name for p in (tmp_path / "two").iterdir()) == ["best.pt", "last.pt"]  # no job files left


def test_two_ranks_on_the_torch_path_with_the_recipe_knobs(tmp_path, shapes, monkeypatch):
    cfg = config(steps=3, val_every=0, val_fraction=0.0, **RECIPE)
    with fused.disabled():
        one = train_deformation_space(shapes, cfg, FLOW, tmp_path / "one", resume=False)
    monkeypatch.setenv("SHAPEFLOW_FUSED", "0")  # the ranks' engine switch
    two = launch(shapes, cfg, FLOW, tmp_path / "two", 2, resume=False)
    assert_gone(two)
    assert_same_run(two, one)


def test_two_ranks_with_a_curl_field_whose_output_bias_has_no_gradient(tmp_path, shapes):
    flow = FlowConfig(
        latent_size=4, widths=(8,), steps=2, divergence_free=True, symmetry_plane="yz", pair_mode="direct"
    )
    cfg = config(steps=2, val_every=0, val_fraction=0.0, **RECIPE)
    one = train_deformation_space(shapes, cfg, flow, tmp_path / "one", resume=False)
    two = launch(shapes, cfg, flow, tmp_path / "two", 2, resume=False)
    assert_gone(two)
    assert_same_run(two, one)


def test_rank_zero_errors_come_back_as_themselves(tmp_path, shapes):
    with pytest.raises(ConfigError, match="not a multiple of world_size 3"):
        launch(shapes, config(), FLOW, tmp_path / "run", 3)  # refused before any process starts
    assert not (tmp_path / "run").exists()
    train_deformation_space(shapes, config(steps=1, val_fraction=0.0), FLOW, tmp_path / "run")
    with pytest.raises(CheckpointError, match="another configuration"):
        launch(shapes, config(steps=2, lr_net=0.5, val_fraction=0.0), FLOW, tmp_path / "run", 2)


def test_one_process_hooks_are_the_identity_and_ranks_take_their_pairs():
    x = torch.arange(16.0).reshape(8, 2)
    assert SINGLE.rows(4, x, None)[0] is x and not SINGLE.active and SINGLE.is_writer
    loss = torch.tensor(3.0)
    assert SINGLE.mean(loss) is loss and SINGLE.any(True) and SINGLE.on_writer(lambda: 7) == 7
    # 4 pairs over 2 ranks: rows 0..3 are the pairs' first shapes, 4..7 their partners; rank 1 takes pairs 2, 3.
    part, none = Shard(1, 2, torch.device("cpu")).rows(4, x, None)
    assert none is None and part[:, 0].tolist() == [4.0, 6.0, 12.0, 14.0]
    with pytest.raises(ConfigError, match="not a multiple"):
        Shard(0, 3, torch.device("cpu")).check(config())
    # A step whose backward follows no call (or two) of the DDP-wrapped network is refused, on every rank alike.
    rank = Shard(0, 2, torch.device("cpu"))
    for calls in (0, 2):
        rank._calls["forwards"] = calls
        with pytest.raises(TrainingError, match=f"exactly once through the DDP wrapper .* not {calls} times"):
            rank.average_grads(torch.zeros(2, requires_grad=True))


def test_points_file_keeps_every_id(tmp_path):
    points = {"a/b": np.ones((3, 3), np.float32), "Stuhl_é": np.zeros((5, 3), np.float32)}
    back = load_points(save_points(tmp_path / "p.npz", points))
    assert list(back) == list(points) and all(np.array_equal(back[k], points[k]) for k in points)


def test_killing_the_launching_process_stops_torchrun_and_its_ranks(tmp_path, shapes):
    """kill -9 of the process that called `launch` (a command killed midway): its torchrun agent dies with
    it, and the ranks with the agent (the kernel's parent-death signal), so none trains on unseen."""
    save_points(tmp_path / "points.npz", shapes)
    code = (
        "import sys\n"
        "from pipeline.data_parallel import launch\n"
        "from shapeflow_model import FlowConfig, TrainConfig, load_points\n"
        f"cfg = TrainConfig(steps=100000, batch_pairs=4, points_per_shape=32, val_every=0, val_fraction=0.0, "
        f"checkpoint_every=100000, device='cpu')\n"
        f"launch(load_points({str(tmp_path / 'points.npz')!r}), cfg, FlowConfig(latent_size=4, widths=(16,), steps=2), "
        f"{str(tmp_path / 'run')!r}, 2, progress=lambda *a: print('step', a[0], flush=True))\n"
    )
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    parent = subprocess.Popen(
        [sys.executable, "-c", code],
        stdout=subprocess.PIPE,
        text=True,
        env=env,
        stdin=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        assert parent.stdout.readline().startswith("step")  # the ranks train
        (agent,) = children(parent.pid)
        ranks = children(agent)
        assert len(ranks) == 2
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(timeout=30)
        deadline = time.monotonic() + 60
        while [pid for pid in (agent, *ranks) if alive(pid)] and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not [pid for pid in (agent, *ranks) if alive(pid)]
    finally:
        if parent.poll() is None:
            os.kill(parent.pid, signal.SIGKILL)
            parent.wait()
        parent.stdout.close()
