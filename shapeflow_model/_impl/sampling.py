"""Point sets of many shapes in one padded tensor, and batched random subsets of them."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch
from torch import Tensor

from .errors import TrainingError


def as_points(sid: str, pts) -> Tensor:
    """Check one shape's points: (N, 3), finite, N >= 1 -> float32 CPU tensor. Errors name the shape."""
    try:
        t = torch.as_tensor(np.asarray(pts.detach().cpu() if isinstance(pts, Tensor) else pts), dtype=torch.float32)
    except (TypeError, ValueError) as exc:
        raise TrainingError(f"shape {sid!r}: points are not a numeric array ({exc})") from exc
    if t.dim() != 2 or t.shape[1] != 3 or t.shape[0] < 1:
        raise TrainingError(f"shape {sid!r}: points must be a non-empty (N, 3) array, got {tuple(t.shape)}")
    if not bool(torch.isfinite(t).all()):
        raise TrainingError(f"shape {sid!r}: points contain NaN or infinite values")
    return t


class PointBank:
    """Shapes' point sets padded into (S, N_max, 3) with their counts, on one device."""

    def __init__(self, ids: Sequence[str], points: Mapping[str, object], device: torch.device):
        self.ids = list(ids)
        pts = [as_points(sid, points[sid]) for sid in self.ids]
        n_max = max(p.shape[0] for p in pts)
        bank = torch.zeros(len(pts), n_max, 3)
        for k, p in enumerate(pts):
            bank[k, : p.shape[0]] = p
        self.points = bank.to(device)
        self.counts = torch.tensor([p.shape[0] for p in pts], dtype=torch.long)
        self.device = device

    def __len__(self) -> int:
        return len(self.ids)

    def sample(self, rows: Tensor, n: int, gen: torch.Generator) -> Tensor:
        """n points drawn uniformly with replacement from each shape in `rows` (R,) -> (R, n, 3).

        Drawn on the CPU generator `gen` so that sampling is reproducible and resumable on any device.
        """
        rows = rows.cpu()
        u = torch.rand(len(rows), n, generator=gen)
        idx = (u * self.counts[rows].unsqueeze(1)).long().clamp_max(self.counts[rows].unsqueeze(1) - 1)
        flat = rows.unsqueeze(1) * self.points.shape[1] + idx
        return self.points.reshape(-1, 3)[flat.reshape(-1).to(self.device)].reshape(len(rows), n, 3)


def mirror_duplicate(x: Tensor, axis: int) -> Tensor:
    """Append the mirror image of each row about the plane normal to `axis`: (B, n, 3) -> (B, 2n, 3)."""
    r = torch.ones(3, dtype=x.dtype, device=x.device)
    r[axis] = -1.0
    return torch.cat((x, x * r), dim=1)
