"""Training losses: symmetric Chamfer (batched, GPU/CPU, no scipy) and the edge-length regulariser."""

from __future__ import annotations

import torch
from torch import Tensor

from . import fused
from .config import CHAMFER_KINDS, ConfigError

# Largest (rows x N x M) distance block built at once (128 MiB of float32).
_MAX_BLOCK = 1 << 25


@torch.no_grad()
def nearest_indices(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """Nearest-neighbour indices both ways: a (B, N, 3), b (B, M, 3) -> (B, N) into b, (B, M) into a."""
    if a.shape[-1] == 3 and a.shape[1] and b.shape[1] and fused.nearest_supported(a, b):
        return fused.nearest_both(a, b)
    rows = max(1, _MAX_BLOCK // max(1, a.shape[1] * b.shape[1]))
    ia, ib = [], []
    for lo in range(0, a.shape[0], rows):
        aa, bb = a[lo : lo + rows], b[lo : lo + rows]
        # |a|^2 + |b|^2 - 2 a.b: one batched matrix product instead of cdist's sqrt and broadcasting.
        d2 = torch.baddbmm((bb * bb).sum(-1).unsqueeze(1), aa, bb.transpose(1, 2), alpha=-2.0)
        d2 += (aa * aa).sum(-1).unsqueeze(2)
        ia.append(d2.argmin(dim=2))
        ib.append(d2.argmin(dim=1))
    return torch.cat(ia), torch.cat(ib)


def _gather(points: Tensor, idx: Tensor) -> Tensor:
    return torch.gather(points, 1, idx.unsqueeze(-1).expand(-1, -1, points.shape[-1]))


def chamfer(a: Tensor, b: Tensor, kind: str = "squared") -> Tensor:
    """Symmetric Chamfer distance per row: a (B, N, 3), b (B, M, 3) -> (B,).

    0.5 * (mean over a of the distance to b + mean over b of the distance to a), with the distance
    squared ("squared", the training loss) or not ("l1": Occupancy Networks' Chamfer-L1). The nearest
    indices are found without gradient, then the matched points are gathered differentiably.
    """
    if kind not in CHAMFER_KINDS:
        raise ConfigError(f"unknown Chamfer kind {kind!r}; valid are {list(CHAMFER_KINDS)}")
    if a.dim() != 3 or b.dim() != 3 or a.shape[0] != b.shape[0] or a.shape[-1] != b.shape[-1]:
        raise ValueError(f"chamfer needs (B, N, D) and (B, M, D), got {tuple(a.shape)} and {tuple(b.shape)}")
    ia, ib = nearest_indices(a.detach(), b.detach())
    d_ab = ((a - _gather(b, ia)) ** 2).sum(-1)
    d_ba = ((b - _gather(a, ib)) ** 2).sum(-1)
    if kind == "l1":
        # The clamp keeps the gradient of sqrt finite where two points coincide.
        d_ab = d_ab.clamp_min(1e-12).sqrt()
        d_ba = d_ba.clamp_min(1e-12).sqrt()
    return 0.5 * (d_ab.mean(-1) + d_ba.mean(-1))


def edge_length_loss(vertices: Tensor, deformed: Tensor, edges: Tensor) -> Tensor:
    """Isometry regulariser: mean | ||e'|| - ||e|| | over mesh edges.

    vertices, deformed: (..., V, 3) before / after the deformation; edges: (E, 2) int vertex indices
    (or (..., E, 2) per batch row). Returns a scalar.
    """
    edges = edges.long()
    if edges.dim() == 2:
        va, vb = vertices[..., edges[:, 0], :], vertices[..., edges[:, 1], :]
        wa, wb = deformed[..., edges[:, 0], :], deformed[..., edges[:, 1], :]
    else:
        va, vb = _gather(vertices, edges[..., 0]), _gather(vertices, edges[..., 1])
        wa, wb = _gather(deformed, edges[..., 0]), _gather(deformed, edges[..., 1])
    before = torch.linalg.vector_norm(va - vb, dim=-1)
    after = torch.linalg.vector_norm(wa - wb, dim=-1)
    return (after - before).abs().mean()


def mesh_edges(faces) -> Tensor:
    """Unique undirected edges (E, 2) of a triangle mesh given its faces (F, 3)."""
    f = torch.as_tensor(faces).long()
    e = torch.cat((f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]))
    e = torch.sort(e, dim=1).values
    return torch.unique(e, dim=0)
