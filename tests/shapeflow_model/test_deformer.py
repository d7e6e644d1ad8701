"""Deformer legs: exact solutions, identity, invertibility, consistency, batching, gradients."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from shapeflow_model import Deformer, FlowConfig, deform_points

# One torch thread for tiny networks (the shared fixture in tests/conftest.py).
pytestmark = pytest.mark.usefixtures("torch_one_thread")


def _model(seed: int = 0, **kw) -> Deformer:
    cfg = FlowConfig(**{"latent_size": 8, "widths": (16, 16), **kw})
    return Deformer(cfg, generator=torch.Generator().manual_seed(seed))


def _data(b=3, n=50, c=8, seed=0, scale=0.3):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(b, n, 3, generator=g) - 0.5
    z = torch.randn(b, c, generator=g) * scale
    z2 = torch.randn(b, c, generator=g) * scale
    return x, z, z2


def _constant_field(model: Deformer, value) -> None:
    with torch.no_grad():
        model.field.net.w_o.zero_()
        model.field.net.b_o.copy_(torch.as_tensor(value, dtype=torch.float32))


@pytest.mark.parametrize("solver", ["rk4", "dopri5", "midpoint"])
def test_zero_field_is_identity(solver):
    m = _model(solver=solver)
    _constant_field(m, [0.0, 0.0, 0.0])
    x, z, z2 = _data()
    assert torch.equal(m.to_hub(x, z), x)
    assert torch.equal(m.from_hub(x, z), x)
    assert torch.equal(m.pair(x, z, z2), x)


@pytest.mark.parametrize("solver", ["rk4", "dopri5", "euler"])
def test_constant_field_translates_by_constant_times_latent_norm(solver):
    m = _model(solver=solver)
    c = torch.tensor([0.3, -0.2, 0.1])
    _constant_field(m, c)
    x, z, z2 = _data()
    nz = torch.linalg.vector_norm(z, dim=-1)[:, None, None]
    nz2 = torch.linalg.vector_norm(z2, dim=-1)[:, None, None]
    tol = 1e-5 if solver == "dopri5" else 1e-6  # float32 rounding over dopri5's many growing steps
    torch.testing.assert_close(m.to_hub(x, z), x + c * nz, atol=tol, rtol=0)
    torch.testing.assert_close(m.from_hub(x, z), x - c * nz, atol=tol, rtol=0)
    torch.testing.assert_close(m.pair(x, z, z2), x + c * (nz - nz2), atol=tol, rtol=0)


@pytest.mark.parametrize("mode", ["hub", "direct"])
def test_phi_ii_is_identity_to_the_bit(mode):
    m = _model(pair_mode=mode)
    x, z, z2 = _data()
    assert torch.equal(m.pair(x, z, z), x)
    # Mixed batch: identity rows exact, the others move.
    z_dst = z.clone()
    z_dst[1] = z2[1]
    y = m.pair(x, z, z_dst)
    assert torch.equal(y[0], x[0]) and torch.equal(y[2], x[2])
    assert (y[1] - x[1]).abs().max() > 1e-3


def test_round_trip_through_hub_dopri5_tight():
    m = _model(solver="dopri5", rtol=1e-7, atol=1e-7).double()
    x, z, _ = _data(scale=0.6)
    x, z = x.double(), z.double()
    h = m.to_hub(x, z)
    assert (h - x).abs().max() > 1e-2  # it really moved
    back = m.from_hub(h, z)
    assert (back - x).abs().max() < 1e-4


def test_direct_mode_inverse_and_oddness():
    m = _model(pair_mode="direct", solver="rk4", steps=16)
    x, z, z2 = _data(scale=0.5)
    y = m.pair(x, z, z2)
    assert (y - x).abs().max() > 1e-2
    assert (m.pair(y, z2, z) - x).abs().max() < 1e-4
    u = torch.randn(4, 8)
    torch.testing.assert_close(m.sign(-u), -m.sign(u))


def test_inference_steps_apply_only_where_no_gradient_is_taken():
    """inference_steps = k without gradient is the arithmetic of steps = k (to the bit); with gradient the
    training grid (steps) stays; and the finer grid closes the round trip to the hub and back tighter."""
    x, z, _ = _data(scale=2.0)
    fine = _model(steps=4, inference_steps=16)
    with torch.no_grad():
        fine.field.net.w_x.mul_(8.0)  # a field that bends space, so that 4 and 16 rk4 steps differ
    plain4, plain16 = _model(steps=4), _model(steps=16)
    plain4.load_state_dict(fine.state_dict())
    plain16.load_state_dict(fine.state_dict())
    with torch.no_grad():
        assert torch.equal(fine.to_hub(x, z), plain16.to_hub(x, z))
        hub16, hub4 = fine.to_hub(x, z), plain4.to_hub(x, z)
        assert (hub16 - hub4).abs().max() > 1e-4
        err16 = (fine.from_hub(hub16, z) - x).abs().max()
        err4 = (plain4.from_hub(hub4, z) - x).abs().max()
    assert err16 < err4 / 10
    assert torch.equal(fine.to_hub(x, z), plain4.to_hub(x, z))  # gradient enabled: the training grid


def test_consistency_fraction_of_the_way():
    """Going alpha of the way from z to the hub == landing on latent (1 - alpha) z."""
    m = _model(solver="rk4", steps=32).double()
    x, z, _ = _data(n=20, scale=0.6)
    x, z = x.double(), z.double()
    alpha = 0.35
    part = m.to_hub(x, z, t_end=alpha)
    z_mid = (1 - alpha) * z
    # the rest of the way from the partial point set is the whole leg of latent (1 - alpha) z ...
    torch.testing.assert_close(m.to_hub(part, z_mid), m.to_hub(x, z), atol=1e-7, rtol=0)
    # ... and via the hub, Phi_{z -> (1 - alpha) z} is the partial deformation.
    torch.testing.assert_close(m.pair(x, z, z_mid), part, atol=1e-7, rtol=0)


def test_consistency_direct_mode():
    m = _model(pair_mode="direct", solver="rk4", steps=32).double()
    x, z, z2 = _data(n=20, scale=0.6)
    x, z, z2 = x.double(), z.double(), z2.double()
    alpha = 0.4
    z_k = z + alpha * (z2 - z)
    full = m._solve(
        x,
        z,
        z2 - z,
        m.sign((z2 - z) / (z2 - z).norm(dim=-1, keepdim=True)) * (z2 - z).norm(dim=-1, keepdim=True),
        0.0,
        alpha,
    )
    torch.testing.assert_close(m.pair(x, z, z_k), full, atol=1e-7, rtol=0)


def test_rows_are_independent_in_a_batch():
    m = _model(solver="rk4")
    x, z, z2 = _data(b=4)
    batch = m.pair(x, z, z2)
    for k in range(4):
        alone = m.pair(x[k : k + 1], z[k : k + 1], z2[k : k + 1])
        torch.testing.assert_close(alone[0], batch[k], atol=1e-6, rtol=0)


def test_nfe_counts_fixed_grid():
    m = _model(solver="rk4", steps=3)
    x, z, z2 = _data()
    z = z.requires_grad_()
    m.nfe.reset()
    y = m.pair(x, z, z2)
    assert m.nfe.forward == 2 * 3 * 4  # two legs x 3 steps x 4 stages
    y.sum().backward()
    assert m.nfe.backward == 2 * 3 * 4


def test_adjoint_gradients_match_backprop():
    x, z, z2 = _data(b=2, n=6)
    grads = []
    for adjoint in (False, True):
        m = _model(solver="dopri5", rtol=1e-10, atol=1e-10, adjoint=adjoint, widths=(8,)).double()
        zz = z.double().clone().requires_grad_()
        xx = x.double().clone().requires_grad_()
        loss = (m.pair(xx, zz, z2.double()) ** 2).sum()
        gp = torch.autograd.grad(loss, [xx, zz, *m.parameters()])
        grads.append(gp)
    # Both are exact only in the limit of zero tolerance; they agree to ~1e-6 of the gradient's scale here.
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b, atol=2e-5, rtol=1e-5)


@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"divergence_free": True, "symmetry_plane": "yz", "activation": "softplus"},
        {"pair_mode": "direct", "activation": "silu"},
    ],
)
def test_gradcheck_tiny_float64(kw):
    m = Deformer(
        FlowConfig(latent_size=2, widths=(4, 4), solver="rk4", steps=2, **kw),
        generator=torch.Generator().manual_seed(1),
    ).double()
    g = torch.Generator().manual_seed(2)
    x = (torch.rand(1, 3, 3, generator=g, dtype=torch.float64) - 0.5).requires_grad_()
    z = torch.randn(1, 2, generator=g, dtype=torch.float64).requires_grad_()
    z2 = torch.randn(1, 2, generator=g, dtype=torch.float64).requires_grad_()
    assert torch.autograd.gradcheck(lambda a, b, c: m.pair(a, b, c), (x, z, z2), eps=1e-6, atol=1e-5)


def test_deform_points_chunked_matches_batched():
    m = _model(solver="rk4")
    g = torch.Generator().manual_seed(3)
    pts = torch.rand(1000, 3, generator=g) - 0.5
    lat = {"a": torch.randn(8, generator=g) * 0.3, "b": torch.randn(8, generator=g) * 0.3}
    whole = m.pair(pts[None], lat["a"][None], lat["b"][None])[0].detach().numpy()
    chunked = deform_points(m, lat, pts.numpy(), "a", "b", chunk=333)
    assert chunked.dtype == np.float32 and chunked.shape == (1000, 3)
    np.testing.assert_allclose(chunked, whole, atol=1e-6)
    canon = deform_points(m, lat, pts, "a", None, chunk=400)
    np.testing.assert_allclose(canon, m.to_hub(pts[None], lat["a"][None])[0].detach().numpy(), atol=1e-6)
    back = deform_points(m, lat, canon, None, "a")
    np.testing.assert_allclose(back, pts.numpy(), atol=1e-4)
    assert np.array_equal(deform_points(m, lat, pts, "b", "b"), pts.numpy())
    with pytest.raises(KeyError, match="zz"):
        deform_points(m, lat, pts, "zz", None)


def test_shape_checks():
    m = _model()
    x, z, z2 = _data()
    with pytest.raises(ValueError, match="points must be"):
        m.to_hub(x[0], z)
    with pytest.raises(ValueError, match="latents must be"):
        m.pair(x, z[:, :4], z2)
