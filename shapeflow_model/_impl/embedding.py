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

from .config import ConfigError, EmbedConfig
from .deformer import Deformer
from .errors import TrainingError
from .losses import chamfer
from .sampling import PointBank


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
    fit = _Fit(model, cfg, train_latents, train_points, new_points, ref_ids)
    z = fit.start(ref_ids, train_points, train_latents).requires_grad_(True)
    losses = fit.fit(z)
    z_final = z.detach()
    final = fit.score(z_final) if score else {}
    return EmbedResult({sid: z_final[i].cpu().clone() for i, sid in enumerate(fit.new_ids)}, losses, final)


class _Fit:
    """One batched embedding: the reference pool and its points at the hub (fixed during the fit), the new
    shapes' points, the objective, the Adam loop and the final score. One generator draws everything, in
    the order the fit asks (the pool, its points, the start, each iteration's points and references)."""

    def __init__(self, model: Deformer, cfg: EmbedConfig, train_latents, train_points, new_points, ref_ids):
        self.model, self.cfg = model, cfg
        self.dev, self.dtype = model.device, next(model.parameters()).dtype
        self.gen = torch.Generator().manual_seed(int(cfg.seed))
        pool_idx = torch.randperm(len(ref_ids), generator=self.gen)[: max(1, min(cfg.ref_pool, len(ref_ids)))]
        pool = [ref_ids[int(k)] for k in pool_idx]
        self.n_pts = int(cfg.points_per_shape)
        ref_bank = PointBank(pool, train_points, self.dev)
        latents = [torch.as_tensor(train_latents[sid]).reshape(-1) for sid in pool]
        self.z_ref = torch.stack(latents).to(self.dev, self.dtype)
        self.new_ids = list(new_points)
        self.new_bank = PointBank(self.new_ids, new_points, self.dev)
        self.m, self.p = len(self.new_ids), len(pool)
        self.k_refs = max(1, min(int(cfg.refs), self.p))
        with torch.no_grad():
            self.x_ref = ref_bank.sample(torch.arange(self.p), self.n_pts, self.gen).to(self.dtype)
            self.h_ref = model.to_hub(self.x_ref, self.z_ref)  # Phi_i0(X_i): fixed during the fit

    def start(self, ref_ids, train_points, train_latents) -> Tensor:
        """The new latents' start: N(0, init_std^2), plus the nearest reference's latent with init "nearest"."""
        c = self.model.cfg.latent_size
        z = (torch.randn(self.m, c, generator=self.gen) * self.cfg.init_std).to(self.dev, self.dtype)
        if self.cfg.init == "nearest":
            z = z + _nearest_reference_latents(
                self.new_bank,
                ref_ids,
                train_points,
                train_latents,
                self.n_pts,
                self.gen,
                self.dev,
                self.dtype,
                self.cfg.chamfer,
            )
        return z

    def sample_new(self) -> Tensor:
        return self.new_bank.sample(torch.arange(self.m), self.n_pts, self.gen).to(self.dtype)

    def objective(self, z: Tensor, x_new: Tensor, pick: Tensor) -> Tensor:
        """Per new shape: mean over its references of both Chamfer terms. pick (m, k) into the pool."""
        m, k = self.m, pick.shape[1]
        h_new = self.model.to_hub(x_new, z)  # (m, n, 3)
        rows_new = h_new.repeat_interleave(k, dim=0)  # (m k, n, 3): to reference i
        z_rep = z.repeat_interleave(k, dim=0)
        flat = pick.reshape(-1).to(self.dev)
        states = torch.cat((rows_new, self.h_ref[flat]))
        lats = torch.cat((self.z_ref[flat], z_rep))
        out = self.model.from_hub(states, lats)
        targets = torch.cat((self.x_ref[flat], x_new.repeat_interleave(k, dim=0)))
        per_row = chamfer(out, targets, self.cfg.chamfer)
        return (per_row[: m * k] + per_row[m * k :]).reshape(m, k).mean(1)

    def fit(self, z: Tensor) -> list[float]:
        """`iterations` Adam updates of `z` (in place); the mean objective per iteration, before its update."""
        opt = torch.optim.Adam([z], lr=self.cfg.lr)
        losses: list[float] = []
        for _ in range(int(self.cfg.iterations)):
            x_new = self.sample_new()
            pick = torch.argsort(torch.rand(self.m, self.p, generator=self.gen), dim=1)[:, : self.k_refs]
            per_shape = self.objective(z, x_new, pick)
            loss = per_shape.sum()
            if not bool(torch.isfinite(loss)):
                bad = [self.new_ids[i] for i in torch.nonzero(~torch.isfinite(per_shape)).flatten().tolist()]
                raise TrainingError(f"embed_shapes: non-finite objective for shape(s) {bad[:5]}")
            losses.append(float(loss.detach()) / self.m)
            # Gradient for z only: the network's .grad buffers are left untouched.
            (grad,) = torch.autograd.grad(loss, [z])
            z.grad = grad
            opt.step()
        return losses

    def score(self, z: Tensor) -> dict[str, float]:
        """Each new shape's objective against every reference of the pool (in blocks of rows, to bound memory)."""
        m, p = self.m, self.p
        with torch.no_grad():
            x_new = self.sample_new()
            scores = torch.zeros(m, device=self.dev, dtype=self.dtype)
            block = max(1, 4096 // max(1, m))
            for lo in range(0, p, block):
                cols = torch.arange(lo, min(p, lo + block))
                scores += self.objective(z, x_new, cols.unsqueeze(0).expand(m, -1)) * len(cols)
            scores /= p
        return {sid: float(scores[i]) for i, sid in enumerate(self.new_ids)}
