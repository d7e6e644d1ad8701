"""Chamfer and edge-length losses against known answers and brute force."""

from __future__ import annotations

import math

import pytest
import torch

from shapeflow_model import ConfigError, chamfer, edge_length_loss, mesh_edges


def test_chamfer_known_values():
    a = torch.zeros(1, 1, 3)
    b = torch.tensor([[[0.3, 0.4, 0.0]]])
    assert float(chamfer(a, b, "squared")) == pytest.approx(0.25)
    assert float(chamfer(a, b, "l1")) == pytest.approx(0.5)
    x = torch.rand(2, 100, 3)
    assert torch.equal(chamfer(x, x), torch.zeros(2))
    # one extra far point in y: x -> y is exact, y -> x pays only for that point
    far = torch.tensor([10.0, 0.0, 0.0])
    y = torch.cat((x, far.expand(2, 1, 3)), dim=1)
    d2 = ((x - far) ** 2).sum(-1).min(dim=1).values
    torch.testing.assert_close(chamfer(x, y), 0.5 * d2 / 101, rtol=1e-5, atol=0)


@pytest.mark.parametrize("kind", ["squared", "l1"])
def test_chamfer_matches_brute_force(kind):
    g = torch.Generator().manual_seed(0)
    a = torch.rand(3, 70, 3, generator=g)
    b = torch.rand(3, 90, 3, generator=g)
    d = torch.cdist(a.double(), b.double())
    if kind == "squared":
        d = d**2
    ref = 0.5 * (d.min(2).values.mean(1) + d.min(1).values.mean(1))
    torch.testing.assert_close(chamfer(a, b, kind).double(), ref, atol=1e-6, rtol=1e-5)


def test_chamfer_gradient_pulls_points_together():
    a = torch.zeros(1, 1, 3, requires_grad=True)
    b = torch.tensor([[[1.0, 0.0, 0.0]]])
    chamfer(a, b).sum().backward()
    assert a.grad[0, 0, 0] < 0 and a.grad[0, 0, 1:].abs().max() == 0
    with pytest.raises(ConfigError):
        chamfer(a, b, "l3")


def test_edge_length_loss_known_values():
    v = torch.rand(1, 10, 3)
    f = torch.tensor([[0, 1, 2], [2, 3, 4], [4, 5, 6]])
    e = mesh_edges(f)
    assert e.shape == (9, 2)
    rot = torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    assert float(edge_length_loss(v, v @ rot.T + 0.5, e)) == pytest.approx(0.0, abs=1e-6)
    lengths = torch.linalg.vector_norm(v[0, e[:, 0]] - v[0, e[:, 1]], dim=-1)
    assert float(edge_length_loss(v, 1.5 * v, e)) == pytest.approx(0.5 * float(lengths.mean()), rel=1e-5)
    # per-row edges (B, E, 2)
    eb = e.unsqueeze(0)
    assert float(edge_length_loss(v, 2 * v, eb)) == pytest.approx(float(lengths.mean()), rel=1e-5)
    assert not math.isnan(float(edge_length_loss(v, v, e)))
