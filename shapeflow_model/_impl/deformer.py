"""The ShapeFlow deformer: ODE legs to and from the hub, pairs as their composition.

Hub-and-spoke legs (docs/MODEL.md), shape i with latent z_i, t in [0, 1]:
    to hub:    dx/dt = h(x, (1 - t) z_i) * ||z_i||,   Phi_i0(x) = x(1)
    from hub:  the same ODE integrated backward from t = 1 to t = 0 (Phi_0i = Phi_i0^-1)
    pair:      Phi_ij = Phi_0j o Phi_i0, two separate solves (never one solve across the kink at the hub);
               Phi_ii returns its input exactly.
Direct mode (no hub), one solve:  dx/dt = h(x, z_i + t (z_j - z_i)) * s(u) * ||z_j - z_i||,
u = (z_j - z_i) / ||z_j - z_i||, s odd, so that Phi_ji = Phi_ij^-1.

Every call takes the latents as arguments (a batch of B shapes, each its own latent, in one solve of the
state (B, N, 3)); nothing about a call is kept on the module except the NFE statistics.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn
from torchdiffeq import odeint, odeint_adjoint

from . import fused
from .config import FlowConfig
from .networks import SignNet, VelocityField


def default_device() -> torch.device:
    """CUDA when present, else CPU."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def resolve_device(name: str | torch.device | None) -> torch.device:
    if name is None or str(name) == "auto":
        return default_device()
    return torch.device(name)


@dataclass
class NFECounter:
    """Function evaluations of the ODE right-hand side (statistics only).

    `forward`: evaluations (in the forward solves, and in the adjoint's backward solves);
    `backward`: vector-Jacobian products through an evaluation during backpropagation (direct backprop: one
    per recorded evaluation; adjoint: one per step of the augmented backward ODE).
    """

    forward: int = 0
    backward: int = 0

    def reset(self) -> None:
        self.forward = 0
        self.backward = 0


class _LegFunc(nn.Module):
    """Right-hand side of one solve: h(x, z(t)) * scale with z(t) = z0 + t dz as precomputed context.

    A module (not a closure) so that odeint_adjoint can take it; it is built per solve and discarded.
    """

    def __init__(
        self,
        field: VelocityField,
        a: Tensor,
        d: Tensor | None,
        scale: Tensor,
        t_lo: float,
        t_hi: float,
        counter: NFECounter,
    ):
        super().__init__()
        self.field = field
        self.a, self.d, self.scale = a, d, scale
        self.t_lo, self.t_hi = t_lo, t_hi
        self.counter = counter

    def _count_vjp(self, grad: Tensor) -> None:
        self.counter.backward += 1

    def forward(self, t: Tensor, x: Tensor) -> Tensor:
        self.counter.forward += 1
        # Adaptive solvers may probe past the end of [0, 1]; the latent path is clamped there.
        t = torch.clamp(t, self.t_lo, self.t_hi)
        lat = self.a if self.d is None else self.a + t * self.d
        out = self.field(x, lat) * self.scale
        if out.requires_grad:
            out.register_hook(self._count_vjp)
        return out


class Deformer(nn.Module):
    """Learnable deformations among shapes: `to_hub`, `from_hub`, `pair` on batched point sets.

    points: (B, N, 3), latents: (B, c) (one per row), float32 (or float64 after `.double()`).
    """

    def __init__(self, cfg: FlowConfig, generator: torch.Generator | None = None):
        super().__init__()
        self.cfg = cfg
        self.field = VelocityField(cfg, generator)
        self.sign = SignNet(cfg.latent_size, cfg.sign_widths, generator) if cfg.pair_mode == "direct" else None
        self.nfe = NFECounter()

    # ----------------------------------------------------------------------------------------- checks
    def _check(self, points: Tensor, *zs: Tensor) -> None:
        if points.dim() != 3 or points.shape[-1] != 3:
            raise ValueError(f"points must be (B, N, 3), got {tuple(points.shape)}")
        for z in zs:
            if z.dim() != 2 or z.shape[0] != points.shape[0] or z.shape[1] != self.cfg.latent_size:
                raise ValueError(
                    f"latents must be (B, c) = ({points.shape[0]}, {self.cfg.latent_size}), got {tuple(z.shape)}"
                )

    # ------------------------------------------------------------------------------------------ solve
    def _solve(
        self, points: Tensor, z0: Tensor, dz: Tensor, scale: Tensor, t0: float, t1: float, grid: Tensor | None = None
    ) -> Tensor:
        """Integrate dx/dt = h(x, z0 + t dz) * scale (scale (B, 1)) from t0 to t1.

        Returns x(t1) (B, N, 3); with `grid` (times from t0 to t1, fixed-step solvers: one step per
        interval) the states at every grid time instead, (G, B, N, 3). Fixed-step solvers take
        cfg.steps where gradients are taken, cfg.inference_steps (when set) where not."""
        cfg = self.cfg
        a, d = self.field.context(z0, dz)
        dtype, dev = points.dtype, points.device
        steps = cfg.steps if torch.is_grad_enabled() or cfg.inference_steps is None else cfg.inference_steps
        fixed = grid if grid is not None else torch.linspace(t0, t1, steps + 1, dtype=dtype, device=dev)
        if not cfg.adaptive and fused.supports(cfg, points, torch.is_grad_enabled(), probe=time_leg):
            return self._solve_fused(points, a, d, scale.reshape(-1), fixed, every=grid is not None)
        func = _LegFunc(self.field, a, d, scale.unsqueeze(-1), min(t0, t1), max(t0, t1), self.nfe)
        if cfg.adaptive:
            t = grid if grid is not None else torch.tensor([t0, t1], dtype=dtype, device=dev)
            # step_t = [t1]: the last step ends exactly at t1 instead of overshooting and interpolating.
            options = {"step_t": torch.tensor([t1], dtype=dtype, device=dev)}
            kw = dict(rtol=cfg.rtol, atol=cfg.atol, method=cfg.solver, options=options)
        else:
            t = fixed  # the grid itself
            kw = dict(method=cfg.solver)
        if cfg.adjoint and torch.is_grad_enabled():
            # The latent context (a, d, scale) is handed over as adjoint parameters, and the parameters
            # that only feed it are left out, so that no gradient is counted twice.
            ctx_ids = {id(p) for p in self.field.net.context_parameters()}
            params = [p for p in self.field.parameters() if id(p) not in ctx_ids]
            params += [x for x in (a, d, func.scale) if x is not None and x.requires_grad]
            params = [p for p in params if p.requires_grad]
            ys = odeint_adjoint(func, points, t, adjoint_params=tuple(params), **kw)
        else:
            ys = odeint(func, points, t, **kw)
        return ys if grid is not None else ys[-1]

    def _solve_fused(self, points: Tensor, a: Tensor, d: Tensor, scale: Tensor, grid: Tensor, every: bool) -> Tensor:
        """The fused CPU engine (fused.py): the whole grid in one call, or one call per interval when every
        grid time's state is wanted (the same arithmetic: a fixed-step solver steps interval by interval)."""
        grad = torch.is_grad_enabled()
        if not every:
            self.nfe.forward += 4 * (len(grid) - 1)
            self.nfe.backward += 4 * (len(grid) - 1) if grad else 0
            return fused.solve_leg(self.field.net, points, a, d, scale, grid, self.field.symmetry_axis)
        states = [points]
        for k in range(len(grid) - 1):
            self.nfe.forward += 4
            self.nfe.backward += 4 if grad else 0
            states.append(
                fused.solve_leg(self.field.net, states[-1], a, d, scale, grid[k : k + 2], self.field.symmetry_axis)
            )
        return torch.stack(states)

    def _hub_scale(self, z: Tensor) -> Tensor:
        if self.sign is None:
            return torch.linalg.vector_norm(z, dim=-1, keepdim=True)
        # Direct mode's to-hub leg is the direct path from z to 0.
        return self._direct_scale(-z)

    def _direct_scale(self, dz: Tensor) -> Tensor:
        """s(u) |dz| with u = dz / |dz|: the velocity scale of a direct solve along dz (B, c) -> (B, 1)."""
        norm = torch.linalg.vector_norm(dz, dim=-1, keepdim=True)
        return self.sign(dz / norm.clamp_min(torch.finfo(dz.dtype).tiny)) * norm

    def to_hub(self, points: Tensor, z: Tensor, t_end: float = 1.0) -> Tensor:
        """Phi_i0: deform shape rows to the hub (latent 0). points (B, N, 3), z (B, c) -> (B, N, 3).

        `t_end` < 1 stops part way: by consistency this equals the whole leg of latent (1 - t_end) z
        followed by nothing, i.e. the point set seen at latent (1 - t_end) z.
        """
        self._check(points, z)
        return self._solve(points, z, -z, self._hub_scale(z), 0.0, float(t_end))

    def from_hub(self, points: Tensor, z: Tensor) -> Tensor:
        """Phi_0j: deform hub points to shape rows with latents z: (B, N, 3), (B, c) -> (B, N, 3)."""
        self._check(points, z)
        return self._solve(points, z, -z, self._hub_scale(z), 1.0, 0.0)

    def pair(self, points: Tensor, z_src: Tensor, z_dst: Tensor) -> Tensor:
        """Phi_ij: deform rows from latent z_src to z_dst; rows with z_src == z_dst come back exactly."""
        self._check(points, z_src, z_dst)
        same = (z_src == z_dst).all(dim=-1)
        if bool(same.all()):
            return points.clone()
        if self.sign is None:
            out = self.from_hub(self.to_hub(points, z_src), z_dst)
        else:
            dz = z_dst - z_src
            out = self._solve(points, z_src, dz, self._direct_scale(dz), 0.0, 1.0)
        if bool(same.any()):
            out = torch.where(same[:, None, None], points, out)
        return out

    def forward(
        self, points: Tensor, z_src: Tensor, z_dst: Tensor, with_hub: bool = False
    ) -> Tensor | tuple[Tensor, Tensor]:
        """`pair`; `with_hub`: (Phi_ij(x), Phi_i0(x)), the pair and the points at the hub, its own first leg in
        hub mode (one more solve in direct mode). The training step calls the network once, through this
        (what DistributedDataParallel wraps: one forward per backward)."""
        if not with_hub:
            return self.pair(points, z_src, z_dst)
        hub = self.to_hub(points, z_src)
        out = self.from_hub(hub, z_dst) if self.sign is None else self.pair(points, z_src, z_dst)
        return out, hub

    def trajectory(self, points: Tensor, z_src: Tensor, z_dst: Tensor, grid: Tensor) -> Tensor:
        """Direct mode: the states of the solve from z_src to z_dst at every time of `grid` (0 .. 1, one
        solver step per interval for fixed-step solvers): (B, N, 3) -> (G, B, N, 3). By consistency the state
        at time a is the deformation to the latent z_src + a (z_dst - z_src)."""
        self._check(points, z_src, z_dst)
        if self.sign is None:
            raise ValueError("trajectory needs pair_mode='direct' (a hub pair is two solves with a kink between)")
        dz = z_dst - z_src
        return self._solve(points, z_src, dz, self._direct_scale(dz), float(grid[0]), float(grid[-1]), grid)

    def velocity(self, points: Tensor, z: Tensor) -> Tensor:
        """h(x, z) itself (no leg scaling): (B, N, 3), (B, c) -> (B, N, 3)."""
        self._check(points, z)
        return self.field.field(points, z)

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device


LatentRef = str | None | Tensor | np.ndarray


def _latent(latents: Mapping[str, Tensor], ref: LatentRef, c: int, dev, dtype) -> Tensor:
    if ref is None:
        return torch.zeros(c, device=dev, dtype=dtype)
    if isinstance(ref, str):
        if ref not in latents:
            raise KeyError(f"shape {ref!r} has no latent code (known: {len(latents)} shapes)")
        ref = latents[ref]
    z = torch.as_tensor(ref, dtype=dtype, device=dev).reshape(-1)
    if z.numel() != c:
        raise ValueError(f"latent code has {z.numel()} entries, the model expects {c}")
    return z


@torch.no_grad()
def deform_points(
    model: Deformer,
    latents: Mapping[str, Tensor],
    points: np.ndarray | Tensor,
    src: LatentRef,
    dst: LatentRef,
    chunk: int = 32768,
) -> np.ndarray:
    """Deform a large point set (N, 3) from shape `src` to shape `dst`, chunked over N, without gradients.

    src / dst: a shape id (looked up in `latents`), a latent vector (c,), or None for the hub (canonical
    space). So canonicalising a shape's mesh is `deform_points(model, latents, verts, sid, None)`.
    Returns float32 (N, 3). With an adaptive solver each chunk takes its own steps, so results depend
    slightly on `chunk` (within the solver tolerance); fixed-step solvers do not.
    """
    dev = model.device
    dtype = next(model.parameters()).dtype
    pts = torch.as_tensor(np.asarray(points) if not isinstance(points, Tensor) else points)
    if pts.dim() != 2 or pts.shape[-1] != 3:
        raise ValueError(f"points must be (N, 3), got {tuple(pts.shape)}")
    c = model.cfg.latent_size
    zs = _latent(latents, src, c, dev, dtype)
    zd = _latent(latents, dst, c, dev, dtype)
    out = np.empty((pts.shape[0], 3), dtype=np.float32)
    if bool((zs == zd).all()):
        out[:] = pts.detach().cpu().numpy()
        return out
    for lo in range(0, pts.shape[0], max(1, int(chunk))):
        x = pts[lo : lo + chunk].to(device=dev, dtype=dtype).unsqueeze(0)
        if src is None:
            y = model.from_hub(x, zd[None])
        elif dst is None:
            y = model.to_hub(x, zs[None])
        else:
            y = model.pair(x, zs[None], zd[None])
        out[lo : lo + chunk] = y[0].cpu().numpy()
    return out


def time_leg(cfg, points: int, grad: bool) -> tuple[float, float]:
    """The fused engine's timing probe: seconds of one leg on the engine and on the torch path, best of two
    interleaved, on `points` random points (at most fused.PROBE_POINTS) of a freshly initialised network of
    cfg's shape."""
    # Solves without gradient take the training grid here too: the ratio is per step, the probe 4x cheaper.
    model = Deformer(cfg.replace(inference_steps=None), generator=torch.Generator().manual_seed(0))
    g = torch.Generator().manual_seed(0)
    total = min(max(points, 1), fused.PROBE_POINTS)
    rows = min(16, total)
    x = torch.rand(rows, total // rows, 3, generator=g) - 0.5
    z = torch.randn(rows, cfg.latent_size, generator=g) * 0.3

    def leg() -> float:
        start = time.perf_counter()
        if grad:
            model.to_hub(x, z).square().sum().backward()
        else:
            with torch.no_grad():
                model.to_hub(x, z)
        return time.perf_counter() - start

    best = {True: float("inf"), False: float("inf")}
    for _ in range(3):  # the first round warms both paths up
        for engine in (True, False):
            with fused.forced(engine):
                best[engine] = min(best[engine], leg())
    return best[True], best[False]
