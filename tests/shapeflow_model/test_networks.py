"""Flow network variants: Jacobian, divergence-free (div ~ 0, volume kept), mirror symmetry, both."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from shapeflow_model import Deformer, FlowConfig

# One torch thread for tiny networks (the shared fixture in tests/conftest.py).
pytestmark = pytest.mark.usefixtures("torch_one_thread")


def _model(seed=0, **kw) -> Deformer:
    cfg = FlowConfig(**{"latent_size": 8, "widths": (32, 32), "activation": "softplus", **kw})
    return Deformer(cfg, generator=torch.Generator().manual_seed(seed)).double()


def _points(b=2, n=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(b, n, 3, generator=g, dtype=torch.float64) - 0.5
    z = torch.randn(b, 8, generator=g, dtype=torch.float64) * 0.5
    return x, z


def _autograd_jacobian(f, x):
    """J[..., a, b] = d f_a / d x_b by autograd (reference for the forward-mode tangents)."""
    x = x.clone().requires_grad_()
    y = f(x)
    rows = [torch.autograd.grad(y[..., a].sum(), x, create_graph=True)[0] for a in range(3)]
    return torch.stack(rows, dim=-2)


@pytest.mark.parametrize("scale", [1.0, 6.0])
@pytest.mark.parametrize("skip", [True, False])
@pytest.mark.parametrize("act", ["elu", "silu", "softplus"])
def test_forward_mode_jacobian_matches_autograd(act, skip, scale):
    m = _model(activation=act, skip_input=skip, input_scale=scale)
    x, z = _points()
    a, _ = m.field.net.context(z, None)
    ref = _autograd_jacobian(lambda p: m.field.net(p, a), x)
    torch.testing.assert_close(m.field.net.jacobian_t(x, a).transpose(-1, -2), ref, atol=1e-10, rtol=1e-8)


@pytest.mark.parametrize("plane", [None, "yz", "xy"])
@pytest.mark.parametrize("act", ["elu", "silu", "softplus"])
def test_divergence_free_field_has_zero_divergence(act, plane):
    m = _model(activation=act, divergence_free=True, symmetry_plane=plane)
    x, z = _points()
    jac = _autograd_jacobian(lambda p: m.velocity(p, z), x)
    div = jac.diagonal(dim1=-2, dim2=-1).sum(-1)
    h = m.velocity(x, z)
    assert h.abs().mean() > 1e-3  # a real field, not zero
    assert div.abs().max() < 1e-10 * max(1.0, float(jac.detach().abs().max()))


def test_plain_field_is_not_divergence_free():
    m = _model()
    x, z = _points()
    jac = _autograd_jacobian(lambda p: m.velocity(p, z), x)
    assert jac.diagonal(dim1=-2, dim2=-1).sum(-1).abs().mean() > 1e-3


def _volume(v: np.ndarray, f: np.ndarray) -> float:
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def test_divergence_free_flow_keeps_sphere_volume():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.4)
    v0 = torch.as_tensor(sphere.vertices)[None]
    f = np.asarray(sphere.faces)
    vol0 = _volume(sphere.vertices, f)
    z = torch.randn(1, 8, generator=torch.Generator().manual_seed(5), dtype=torch.float64) * 0.7
    moved = {}
    for div_free in (True, False):
        m = _model(seed=3, divergence_free=div_free, solver="rk4", steps=8)
        with torch.no_grad():
            moved[div_free] = m.to_hub(v0, z)[0].numpy()
    disp = np.linalg.norm(moved[True] - sphere.vertices, axis=1).mean()
    assert disp > 0.02  # it deforms visibly (5% of the radius)
    assert abs(_volume(moved[True], f) / vol0 - 1) < 1e-3
    # The same test sees volume change in an unconstrained flow (so it can tell the two apart).
    assert abs(_volume(moved[False], f) / vol0 - 1) > 1e-3


def _mirror(axis: int) -> torch.Tensor:
    r = torch.ones(3, dtype=torch.float64)
    r[axis] = -1
    return r


@pytest.mark.parametrize("div_free", [False, True])
@pytest.mark.parametrize("plane,axis", [("yz", 0), ("xz", 1), ("xy", 2)])
def test_mirror_symmetry_of_field_and_flow(plane, axis, div_free):
    m = _model(symmetry_plane=plane, divergence_free=div_free, solver="rk4", steps=4)
    x, z = _points()
    _, z2 = _points(seed=1)
    r = _mirror(axis)
    torch.testing.assert_close(m.velocity(x * r, z), m.velocity(x, z) * r, atol=1e-12, rtol=0)
    with torch.no_grad():
        y = m.pair(x, z, z2)
        y_mirror = m.pair(x * r, z, z2)
    assert (y - x).abs().max() > 1e-2
    torch.testing.assert_close(y_mirror, y * r, atol=1e-12, rtol=0)
    # points on the mirror plane stay on it
    on_plane = x.clone()
    on_plane[..., axis] = 0
    with torch.no_grad():
        assert m.pair(on_plane, z, z2)[..., axis].abs().max() < 1e-12


def test_unsymmetric_field_is_not_mirror_symmetric():
    m = _model()
    x, z = _points()
    r = _mirror(0)
    assert (m.velocity(x * r, z) - m.velocity(x, z) * r).abs().max() > 1e-3


def test_symmetric_potential_is_a_pseudo_vector():
    """curl of A(x) = (g(x) - R g(Rx))/2 equals the symmetrised curl the network uses."""
    m = _model(divergence_free=True, symmetry_plane="yz")
    x, z = _points()
    r = _mirror(0)
    a, _ = m.field.net.context(z, None)

    def potential(p):
        return 0.5 * (m.field.net(p, a) - m.field.net(p * r, a) * r)

    jac = _autograd_jacobian(potential, x)  # J[a, b] = dA_a/dx_b
    curl = torch.stack(
        (jac[..., 2, 1] - jac[..., 1, 2], jac[..., 0, 2] - jac[..., 2, 0], jac[..., 1, 0] - jac[..., 0, 1]),
        dim=-1,
    )
    torch.testing.assert_close(curl, m.velocity(x, z), atol=1e-12, rtol=0)
    # parity: A(Rx) = -R A(x)
    torch.testing.assert_close(potential(x * r), -potential(x) * r, atol=1e-12, rtol=0)
