"""The fused CPU engine (shapeflow_model/_impl/fused.py + _fused/fused_flow.c) against the torch path it replaces,
on every target this CPU runs.

The tests run with SHAPEFLOW_FUSED=require: where the engine cannot be built they fail instead of passing
on the torch path."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys

import pytest
import torch

from shapeflow_model import Deformer, FlowConfig, chamfer, fused
from shapeflow_model._impl.deformer import time_leg
from shapeflow_model._impl.losses import nearest_indices

HERE = [t.name for t in fused.runnable_targets()]  # every target this CPU runs, best first


@pytest.fixture(autouse=True)
def require_the_engine(monkeypatch):
    monkeypatch.setenv("SHAPEFLOW_FUSED", "require")


@pytest.fixture(params=HERE)
def target(request):
    with fused.using_target(request.param):
        yield fused.active_target()


def _grads(model: Deformer, x: torch.Tensor, zs: torch.Tensor, zd: torch.Tensor, weights: torch.Tensor):
    x = x.clone().requires_grad_(True)
    zs = zs.clone().requires_grad_(True)
    zd = zd.clone().requires_grad_(True)
    out = model.pair(x, zs, zd)
    params = [p for p in model.parameters()]
    grads = torch.autograd.grad((out * weights).sum(), [x, zs, zd, *params])
    return out.detach(), grads


def _compare(cfg: FlowConfig, b: int = 5, n: int = 37, seed: int = 0) -> None:
    torch.manual_seed(seed)
    model = Deformer(cfg, generator=torch.Generator().manual_seed(seed))
    x = torch.rand(b, n, 3) - 0.5
    zs, zd = torch.randn(b, cfg.latent_size) * 0.4, torch.randn(b, cfg.latent_size) * 0.4
    w = torch.randn(b, n, 3)
    assert fused.supports(cfg, x, grad=True)
    out_f, g_f = _grads(model, x, zs, zd, w)
    with fused.disabled():
        assert not fused.supports(cfg, x, grad=True)
        out_t, g_t = _grads(model, x, zs, zd, w)
    assert (out_f - out_t).abs().max() < 2e-6
    for gf, gt in zip(g_f, g_t, strict=True):
        assert (gf - gt).abs().max() <= 2e-5 * max(1.0, float(gt.abs().max()))


@pytest.mark.parametrize(
    "overrides",
    [
        {},  # the light preset: 3 x 64 ELU, latent fed to the first layer only
        {"skip_input": True},  # x and z fed to every hidden layer (IM-NET)
        {"widths": (32, 16), "activation": "relu", "latent_size": 8},  # widths below one 64-float block
        {"widths": (96, 48), "activation": "leakyrelu", "steps": 3},
        {"pair_mode": "direct"},  # one solve with the sign network's scale
        {"symmetry_plane": "yz"},  # mirror-symmetric: the MLP at x and at its reflection
        {"symmetry_plane": "xy", "skip_input": True, "pair_mode": "direct"},
        {"input_scale": 6.0, "skip_input": True},  # the network sees 6 x: folded into the x weights
    ],
)
def test_fused_leg_matches_torchdiffeq_rk4_values_and_gradients(overrides, target):
    # 37 points: two full tiles of 16 and a padded one, whose padding must contribute nothing.
    assert fused.library().target == target
    _compare(FlowConfig.preset("light", **overrides))


def test_the_backward_is_the_same_with_the_tape_kept_or_solved_again(target, monkeypatch):
    cfg = FlowConfig.preset("light", symmetry_plane="yz")
    model = Deformer(cfg, generator=torch.Generator().manual_seed(4))
    x, z = torch.rand(3, 40, 3) - 0.5, torch.randn(3, cfg.latent_size)
    w = torch.randn(3, 40, 3)
    results = []
    for keep in (True, False):
        lib = fused.library()
        monkeypatch.setattr(lib, "target", dataclasses.replace(target, keep_tape=keep))
        results.append(_grads(model, x, z, z.flip(0), w))
    (out_kept, g_kept), (out_again, g_again) = results
    assert torch.equal(out_kept, out_again)
    for a, b in zip(g_kept, g_again, strict=True):
        assert torch.equal(a, b)  # the same arithmetic: the tape is what the solve computes again


def test_a_second_backward_through_a_retained_graph_gives_the_same_gradients():
    # The first backward hands the kept tape back for reuse; the second must not read a reused buffer.
    cfg = FlowConfig.preset("light")
    model = Deformer(cfg, generator=torch.Generator().manual_seed(6))
    x, z = torch.rand(2, 40, 3) - 0.5, torch.randn(2, cfg.latent_size)
    loss = model.to_hub(x, z).square().sum()
    first = torch.autograd.grad(loss, list(model.parameters()), retain_graph=True)
    model.to_hub(torch.rand(2, 40, 3), z).sum().backward()  # another leg takes the pooled buffer
    second = torch.autograd.grad(loss, list(model.parameters()))
    for a, b in zip(first, second, strict=True):
        assert torch.equal(a, b)


def test_constant_field_moves_every_point_by_scale_times_velocity():
    # w_o = 0: h(x, z) = b_o everywhere, so RK4 is exact: Phi_i0(x) = x + |z| b_o.
    model = Deformer(FlowConfig.preset("light"))
    with torch.no_grad():
        model.field.net.w_o.zero_()
        model.field.net.b_o.copy_(torch.tensor([0.5, -0.25, 1.0]))
    x = torch.rand(3, 20, 3)
    z = torch.randn(3, 32)
    out = model.to_hub(x, z)
    expected = x + z.norm(dim=-1)[:, None, None] * torch.tensor([0.5, -0.25, 1.0])
    assert (out - expected).abs().max() < 1e-6
    back = model.from_hub(out, z)
    assert (back - x).abs().max() < 1e-6


def test_results_do_not_depend_on_the_thread_split():
    model = Deformer(FlowConfig.preset("light"))
    x = torch.rand(8, 100, 3)
    z = torch.randn(8, 32)
    old = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = model.to_hub(x, z)
        torch.set_num_threads(2)
        two = model.to_hub(x, z)
    finally:
        torch.set_num_threads(old)
    assert torch.equal(one, two)  # every point's trajectory is computed alone: bitwise the same


def test_unsupported_configurations_use_the_torch_path():
    x = torch.zeros(1, 4, 3)
    light = FlowConfig.preset("light")
    for cfg in (
        light.replace(divergence_free=True),
        light.replace(solver="dopri5"),
        light.replace(activation="softplus"),
        light.replace(widths=(64, 40)),
    ):
        assert not fused.supports(cfg, x, grad=True)
    assert not fused.supports(light.replace(adjoint=True), x, grad=True)
    assert fused.supports(light.replace(adjoint=True), x, grad=False)  # no gradients: nothing to adjoin
    assert not fused.supports(light, x.double(), grad=True)


def _brute_nearest(a: torch.Tensor, b: torch.Tensor):
    d = ((a[:, :, None, :].double() - b[:, None, :, :].double()) ** 2).sum(-1)
    return d.argmin(2), d.argmin(1)


@pytest.mark.parametrize("shape", [(4, 512, 512), (3, 37, 101), (1, 1, 5), (2, 300, 17)])
def test_nearest_indices_match_brute_force(shape):
    b, n, m = shape
    g = torch.Generator().manual_seed(n + m)
    a, c = torch.rand(b, n, 3, generator=g), torch.rand(b, m, 3, generator=g)
    ia, ic = nearest_indices(a, c)
    ra, rc = _brute_nearest(a, c)

    def dist(p, q, idx):
        return ((p - torch.gather(q, 1, idx[..., None].expand(-1, -1, 3))) ** 2).sum(-1)

    # The same nearest distance everywhere (indices may differ only between points at equal distance).
    assert torch.allclose(dist(a, c, ia), dist(a, c, ra), atol=1e-6)
    assert torch.allclose(dist(c, a, ic), dist(c, a, rc), atol=1e-6)


def test_nearest_ties_go_to_the_first_index_like_argmin():
    a = torch.zeros(1, 1, 3)
    b = torch.tensor([[[1.0, 0, 0], [0, 1.0, 0], [-1.0, 0, 0]]])  # all at distance 1
    ia, ib = nearest_indices(a, b)
    assert ia.tolist() == [[0]] and ib.tolist() == [[0, 0, 0]]


def test_chamfer_is_the_same_on_both_paths():
    g = torch.Generator().manual_seed(3)
    a, b = torch.rand(6, 200, 3, generator=g), torch.rand(6, 150, 3, generator=g)
    fast = chamfer(a, b, "l1")
    with fused.disabled():
        slow = chamfer(a, b, "l1")
    assert torch.allclose(fast, slow, atol=1e-6)


def _python(code: str, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env={**os.environ, **env}, timeout=300
    )


def test_without_a_compiler_the_engine_falls_back_with_a_warning(tmp_path):
    code = (
        "import warnings, torch\n"
        "from shapeflow_model import Deformer, FlowConfig, fused\n"
        "with warnings.catch_warnings(record=True) as w:\n"
        "    warnings.simplefilter('always')\n"
        "    ok = fused.supports(FlowConfig.preset('light'), torch.zeros(1, 1, 3), True)\n"
        "print(ok, any('torch path' in str(x.message) for x in w))\n"
        "m = Deformer(FlowConfig.preset('light'))\n"
        "print(tuple(m.to_hub(torch.zeros(1, 5, 3), torch.ones(1, 32)).shape))\n"
    )
    env = {"CC": "/nonexistent/cc", "PATH": "/nonexistent", "SHAPEFLOW_CACHE_DIR": str(tmp_path)}
    out = _python(code, **env, SHAPEFLOW_FUSED="auto")
    assert out.returncode == 0, out.stderr
    assert out.stdout.split("\n")[:2] == ["False True", "(1, 5, 3)"]
    # SHAPEFLOW_FUSED=require fails instead, saying why
    out = _python(code, **env)
    assert out.returncode == 1
    assert "SHAPEFLOW_FUSED=require, but the" in out.stderr and "no C compiler found" in out.stderr


def test_the_capability_variable_lowers_the_target(tmp_path):
    code = "from shapeflow_model import fused; print(fused.active_target().name)"
    env = {"SHAPEFLOW_CACHE_DIR": str(tmp_path)}
    assert _python(code, **env, SHAPEFLOW_CPU_CAPABILITY="").stdout.strip() == HERE[0]
    assert _python(code, **env, SHAPEFLOW_CPU_CAPABILITY="baseline").stdout.strip() == "baseline"
    lacking = [t.name for t in fused.TARGETS if t.name not in HERE]
    for name in lacking:  # a capability this CPU lacks is not raised to: the best it runs, with a warning
        out = _python(code, **env, SHAPEFLOW_CPU_CAPABILITY=name)
        assert out.stdout.strip() == HERE[0] and "cannot run it" in out.stderr
    out = _python(code, **env, SHAPEFLOW_CPU_CAPABILITY="sse9")
    assert out.returncode == 1 and "unknown engine target 'sse9'" in out.stderr


def test_the_engine_is_built_once_for_parallel_processes(tmp_path):
    # A compiler wrapper that logs each compilation: four processes starting together compile once.
    log = tmp_path / "compiles.log"
    wrapper = tmp_path / "cc"
    wrapper.write_text(f'#!/bin/sh\ncase "$*" in *-shared*) echo x >> {log};; esac\nexec cc "$@"\n')
    wrapper.chmod(0o755)
    code = "from shapeflow_model import fused; print(fused.library().path)"
    env = {**os.environ, "CC": str(wrapper), "SHAPEFLOW_CACHE_DIR": str(tmp_path / "cache")}
    procs = [
        subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env=env) for _ in range(4)
    ]
    paths = {p.communicate(timeout=300)[0].strip() for p in procs}
    assert [p.returncode for p in procs] == [0] * 4
    assert len(paths) == 1 and log.read_text().count("x") == 1


@pytest.mark.skipif(HERE[0] not in ("avx512", "avx2"), reason="an x86 CPU with AVX2 or AVX-512")
def test_a_compiler_that_lacks_a_target_falls_back_to_flags_then_to_the_next_target(tmp_path):
    code = "from shapeflow_model import fused; print(fused.library().target.name)"

    def with_compiler(*refused: str) -> subprocess.CompletedProcess:
        wrapper = tmp_path / f"cc-{len(refused)}"
        patterns = "|".join(f"*{r}*" for r in refused)
        wrapper.write_text(f'#!/bin/sh\ncase "$*" in {patterns}) exit 1;; esac\nexec cc "$@"\n')
        wrapper.chmod(0o755)
        return _python(code, CC=str(wrapper), SHAPEFLOW_CACHE_DIR=str(tmp_path / f"cache-{len(refused)}"))

    levels = {"avx512": ("-march=x86-64-v4", "-mavx512"), "avx2": ("-march=x86-64-v3", "-mavx2")}
    # an older compiler without the -march level names: the same target from its feature flags
    assert with_compiler(levels[HERE[0]][0]).stdout.strip() == HERE[0]
    # a compiler that cannot build the best target at all: the next one down, not the torch path
    out = with_compiler(*levels[HERE[0]])
    assert out.returncode == 0 and out.stdout.strip() == HERE[1], out.stderr


def test_an_unwritable_cache_folder_falls_back_to_the_temporary_directory(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")  # a folder cannot be made under a file (root ignores permission bits)
    code = (
        "import tempfile; from shapeflow_model import fused; print(fused.library().path.parent, tempfile.gettempdir())"
    )
    out = _python(code, SHAPEFLOW_CACHE_DIR=str(blocker / "cache"), TMPDIR=str(tmp_path))
    built_in, temp = out.stdout.split()
    assert out.returncode == 0 and built_in.startswith(temp), out.stderr


def test_a_layout_the_c_side_disagrees_with_is_refused(monkeypatch):
    model = Deformer(FlowConfig.preset("light"))
    monkeypatch.setattr(fused.MLPLayout, "grad_size", lambda self: 7)
    with pytest.raises(RuntimeError, match="the C source and fused.py disagree"):
        model.to_hub(torch.zeros(1, 4, 3), torch.ones(1, 32))


def test_the_timing_guard_keeps_the_faster_path_and_remembers_it(tmp_path, monkeypatch):
    monkeypatch.setenv("SHAPEFLOW_FUSED", "auto")
    monkeypatch.setenv("SHAPEFLOW_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(fused, "_choices", {})
    timed = []

    def engine_loses(cfg, points, grad):
        timed.append((points, grad))
        return 0.002, 0.001  # the engine twice as slow as the torch path

    cfg = FlowConfig.preset("light")
    model = Deformer(cfg, generator=torch.Generator().manual_seed(5))
    x, z = torch.rand(2, 50, 3) - 0.5, torch.randn(2, 32)
    assert not fused.supports(cfg, x, grad=True)  # no probe and nothing recorded: the torch path, untimed
    assert not fused.supports(cfg, x, grad=True, probe=engine_loses)
    out = model.to_hub(x, z)
    with fused.disabled():
        assert torch.equal(out, model.to_hub(x, z))  # the torch path's own result
    assert timed == [(100, True)]  # timed once, for this shape and gradient mode only
    (entry,) = json.loads((tmp_path / "engine-choices.json").read_text()).values()
    assert entry == {"engine_s": 0.002, "torch_s": 0.001, "engine": False}
    assert any("NOT used (slower here)" in line for line in fused.choices_made())
    assert "torch path (2.0 ms vs torch path 1.0 ms)" in fused.describe()
    # another process on this machine reads the decision instead of timing again
    monkeypatch.setattr(fused, "_choices", {})
    assert not fused.supports(cfg, x, grad=True, probe=engine_loses) and timed == [(100, True)]
    # where the engine wins it is used
    assert fused.supports(cfg, torch.rand(4, 3000, 3), grad=False, probe=lambda cfg, points, grad: (0.001, 0.002))


def test_a_damaged_or_unwritable_timing_record_is_measured_again(tmp_path, monkeypatch):
    monkeypatch.setenv("SHAPEFLOW_FUSED", "auto")
    monkeypatch.setenv("SHAPEFLOW_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(fused, "_choices", {})
    timed = []
    probe = lambda cfg, points, grad: timed.append(points) or (0.001, 0.002)  # noqa: E731
    cfg, x = FlowConfig.preset("light"), torch.rand(2, 50, 3)
    key = fused._guard_key(cfg, 100, True)
    (tmp_path / "engine-choices.json").write_text(json.dumps({key: {"engine": "yes", "engine_s": -1}}))
    assert fused.supports(cfg, x, grad=True, probe=probe) and timed == [100]  # the malformed entry is not trusted
    assert json.loads((tmp_path / "engine-choices.json").read_text())[key]["engine"] is True
    # a record that cannot be written (a full disk): the decision holds for this process, with a warning
    monkeypatch.setattr(fused, "_choices", {})
    (tmp_path / "engine-choices.json").unlink()

    def disk_full(table, known):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(fused, "_write_choices", disk_full)
    with pytest.warns(UserWarning, match="cannot record its timing"):
        assert fused.supports(cfg, x, grad=True, probe=probe)
    assert timed == [100, 100]  # measured once, not again because it could not be written


def test_the_real_guard_times_both_paths():
    engine_s, torch_s = time_leg(FlowConfig.preset("light"), 300, True)
    assert 0 < engine_s < 10 and 0 < torch_s < 10


def test_trajectory_states_match_on_both_paths_and_end_where_pair_does():
    cfg = FlowConfig.preset("light", pair_mode="direct", latent_size=1, widths=(32, 16))
    model = Deformer(cfg, generator=torch.Generator().manual_seed(2))
    x = torch.rand(2, 30, 3)
    zs, zd = torch.tensor([[-1.0], [0.5]]), torch.tensor([[0.5], [-1.0]])
    grid = torch.linspace(0.0, 1.0, cfg.steps + 1)
    fast = model.trajectory(x, zs, zd, grid)
    with fused.disabled():
        slow = model.trajectory(x, zs, zd, grid)
    assert fast.shape == (cfg.steps + 1, 2, 30, 3)
    assert torch.equal(fast[0], x)
    assert (fast - slow).abs().max() < 2e-6
    assert (fast[-1] - model.pair(x, zs, zd)).abs().max() < 1e-6


def test_inference_grid_is_the_same_on_both_paths():
    # Without gradient the light preset solves on its inference grid (rk4 x 16) on the engine too.
    cfg = FlowConfig.preset("light")
    assert cfg.inference_steps == 16 != cfg.steps
    model = Deformer(cfg, generator=torch.Generator().manual_seed(3))
    coarse = Deformer(cfg.replace(inference_steps=None), generator=torch.Generator().manual_seed(3))
    x = torch.rand(3, 37, 3) - 0.5
    zs, zd = torch.randn(3, cfg.latent_size), torch.randn(3, cfg.latent_size)
    with torch.no_grad():
        assert fused.supports(cfg, x, grad=False)
        fast = model.pair(x, zs, zd)
        with fused.disabled():
            slow = model.pair(x, zs, zd)
            slow4 = coarse.pair(x, zs, zd)
    assert (fast - slow).abs().max() < 2e-6
    assert (slow - slow4).abs().max() > 1e-5  # it is the finer grid, not the training one


def test_a_damaged_cached_engine_is_rebuilt(tmp_path):
    code = "from shapeflow_model import fused; print(fused.library() is not None)"
    first = _python(code, SHAPEFLOW_CACHE_DIR=str(tmp_path))
    assert first.stdout.strip() == "True", first.stderr
    (built,) = tmp_path.glob("fused_flow-*.so")
    built.write_bytes(b"not a shared library")
    again = _python(code, SHAPEFLOW_CACHE_DIR=str(tmp_path))
    assert again.stdout.strip() == "True" and "torch path" not in again.stderr
    assert built.read_bytes()[:4] == b"\x7fELF"
