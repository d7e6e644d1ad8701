"""Encoder-free embedding of new point clouds into a trained deformation space (docs/MODEL.md "Using the space").

For each new shape n only its latent z_n is optimised (network frozen) to minimise
    sum_i C(Phi_0i(Phi_n0(X_n)), X_i) + C(X_n, Phi_0n(Phi_i0(X_i)))
over reference training shapes i. Many new shapes are fitted together: one to-hub solve for all of
them and one from-hub solve for every (new shape, reference) row, per iteration. The references'
hub images Phi_i0(X_i) do not depend on z_n and are computed once.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any

import torch
from torch import Tensor

from ._impl.deformer import Deformer
from ._impl.errors import TrainingError
from ._impl.losses import chamfer
from ._impl.sampling import PointBank
from .config import ConfigError, EmbedConfig


def _nearest_reference_latents(
    new_bank: PointBank,
    ref_ids: list[str],
    train_points,
    train_latents,
    n_pts: int,
    gen: torch.Generator,
    dev,
    dtype,
    kind: str,
) -> Tensor:
    """Latent of the reference nearest (identity Chamfer) to each new shape: (m, c)."""
    m = len(new_bank)
    x_new = new_bank.sample(torch.arange(m), n_pts, gen).to(dtype)
    best = torch.full((m,), float("inf"), device=dev, dtype=dtype)
    arg = torch.zeros(m, dtype=torch.long, device=dev)
    block = 64
    with torch.no_grad():
        for lo in range(0, len(ref_ids), block):
            ids = ref_ids[lo : lo + block]
            bank = PointBank(ids, train_points, dev)
            x_ref = bank.sample(torch.arange(len(ids)), n_pts, gen).to(dtype)
            a = x_new.repeat_interleave(len(ids), dim=0)
            b = x_ref.repeat(m, 1, 1)
            d = chamfer(a, b, kind).reshape(m, len(ids))
            val, idx = d.min(dim=1)
            better = val < best
            best = torch.where(better, val, best)
            arg = torch.where(better, idx + lo, arg)
    table = torch.stack([torch.as_tensor(train_latents[sid]).reshape(-1) for sid in ref_ids]).to(dev, dtype)
    return table[arg]


@dataclass
class EmbedResult:
    """latents: {shape_id: (c,) CPU tensor}; losses: mean objective per iteration (before its update);
    final: {shape_id: objective of the returned latent against the whole reference pool}."""

    latents: dict[str, Tensor]
    losses: list[float] = field(default_factory=list)
    final: dict[str, float] = field(default_factory=dict)


def _embedding(cfg: EmbedConfig | None, changes: dict[str, Any]) -> EmbedConfig:
    """`cfg` (default: EmbedConfig()) with `changes` to its fields; ConfigError naming an unknown one."""
    cfg = cfg or EmbedConfig()
    unknown = sorted(set(changes) - {f.name for f in fields(EmbedConfig)})
    if unknown:
        raise ConfigError(f"embed_shapes: unknown setting(s) {unknown}; EmbedConfig's are {list(cfg.to_dict())}")
    return dataclasses.replace(cfg, **changes) if changes else cfg


def embed_shapes(
    model: Deformer,
    train_latents: Mapping[str, Tensor],
    train_points: Mapping[str, object],
    new_points: Mapping[str, object],
    cfg: EmbedConfig | None = None,
    *,
    score: bool = True,
    **changes: Any,
) -> EmbedResult:
    """Fit latent codes for `new_points` {id: (N, 3)} against the training shapes (network frozen), as
    `cfg` (an `EmbedConfig`; default its defaults) with `changes` to its fields says.

    train_latents {id: (c,)} and train_points {id: (N, 3)}: the references (ids present in both);
    a pool of at most `ref_pool` of them is drawn once, and each iteration compares every new shape with
    `refs` references from that pool. Adam (lr) from N(0, init_std^2), `iterations` updates.
    `init`: "random" (the paper: N(0, init_std^2)) or "nearest" (start from the latent of the reference
    shape nearest to the new one by plain Chamfer, no ODE solve: a retrieval warm start that converges in
    far fewer iterations). `score`: also evaluate each returned latent against the whole pool
    (EmbedResult.final; one more solve).
    The objective is a sum over new shapes, so each shape's fit does not depend on the others in the batch
    (except through an adaptive solver's shared step sizes).
    """
    cfg = _embedding(cfg, changes)
    if not new_points:
        return EmbedResult({})
    ref_ids = [sid for sid in train_latents if sid in train_points]
    if not ref_ids:
        raise TrainingError("embed_shapes: no reference shape has both a latent code and points")
    dev = model.device
    dtype = next(model.parameters()).dtype
    gen = torch.Generator().manual_seed(int(cfg.seed))
    pool_idx = torch.randperm(len(ref_ids), generator=gen)[: max(1, min(cfg.ref_pool, len(ref_ids)))]
    pool = [ref_ids[int(k)] for k in pool_idx]
    n_pts = int(cfg.points_per_shape)
    c = model.cfg.latent_size

    ref_bank = PointBank(pool, train_points, dev)
    z_ref = torch.stack([torch.as_tensor(train_latents[sid]).reshape(-1) for sid in pool]).to(dev, dtype)
    new_ids = list(new_points)
    new_bank = PointBank(new_ids, new_points, dev)
    m, p = len(new_ids), len(pool)
    k_refs = max(1, min(int(cfg.refs), p))

    with torch.no_grad():
        x_ref = ref_bank.sample(torch.arange(p), n_pts, gen).to(dtype)
        h_ref = model.to_hub(x_ref, z_ref)  # Phi_i0(X_i): fixed during the fit

    z = (torch.randn(m, c, generator=gen) * cfg.init_std).to(dev, dtype)
    if cfg.init == "nearest":
        z = z + _nearest_reference_latents(
            new_bank, ref_ids, train_points, train_latents, n_pts, gen, dev, dtype, cfg.chamfer
        )
    z = z.requires_grad_(True)
    opt = torch.optim.Adam([z], lr=cfg.lr)

    def objective(z: Tensor, x_new: Tensor, pick: Tensor) -> Tensor:
        """Per new shape: mean over its references of both Chamfer terms. pick (m, k) into the pool."""
        k = pick.shape[1]
        h_new = model.to_hub(x_new, z)  # (m, n, 3)
        rows_new = h_new.repeat_interleave(k, dim=0)  # (m k, n, 3): to reference i
        z_rep = z.repeat_interleave(k, dim=0)
        flat = pick.reshape(-1).to(dev)
        states = torch.cat((rows_new, h_ref[flat]))
        lats = torch.cat((z_ref[flat], z_rep))
        out = model.from_hub(states, lats)
        targets = torch.cat((x_ref[flat], x_new.repeat_interleave(k, dim=0)))
        per_row = chamfer(out, targets, cfg.chamfer)
        return (per_row[: m * k] + per_row[m * k :]).reshape(m, k).mean(1)

    losses: list[float] = []
    for _ in range(int(cfg.iterations)):
        x_new = new_bank.sample(torch.arange(m), n_pts, gen).to(dtype)
        pick = torch.argsort(torch.rand(m, p, generator=gen), dim=1)[:, :k_refs]
        per_shape = objective(z, x_new, pick)
        loss = per_shape.sum()
        if not bool(torch.isfinite(loss)):
            bad = [new_ids[i] for i in torch.nonzero(~torch.isfinite(per_shape)).flatten().tolist()]
            raise TrainingError(f"embed_shapes: non-finite objective for shape(s) {bad[:5]}")
        losses.append(float(loss.detach()) / m)
        # Gradient for z only: the network's .grad buffers are left untouched.
        (grad,) = torch.autograd.grad(loss, [z])
        z.grad = grad
        opt.step()

    z_final = z.detach()
    final: dict[str, float] = {}
    if not score:
        return EmbedResult({sid: z_final[i].cpu().clone() for i, sid in enumerate(new_ids)}, losses, final)
    with torch.no_grad():
        x_new = new_bank.sample(torch.arange(m), n_pts, gen).to(dtype)
        # All pool references, in blocks of rows to bound memory.
        scores = torch.zeros(m, device=dev, dtype=dtype)
        block = max(1, 4096 // max(1, m))
        for lo in range(0, p, block):
            cols = torch.arange(lo, min(p, lo + block))
            pick = cols.unsqueeze(0).expand(m, -1)
            scores += objective(z_final, x_new, pick) * len(cols)
        scores /= p
        final = {sid: float(scores[i]) for i, sid in enumerate(new_ids)}
    return EmbedResult({sid: z_final[i].cpu().clone() for i, sid in enumerate(new_ids)}, losses, final)
