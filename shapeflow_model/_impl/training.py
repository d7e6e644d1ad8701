"""Hub-and-spoke training of a deformation space over a set of point clouds (auto-decoder).

Each step draws `batch_pairs` random training pairs (i, j), a fresh point subset per shape, and
minimises  C(Phi_ij(X_i), X_j) + C(X_i, Phi_ji(X_j))  (symmetric Chamfer) over the network and the
latent table, all 2 x batch_pairs trajectories in one batched state per leg.

Held-out shapes (never trained on) decide the best checkpoint: at each validation their latents are
fitted with the network frozen (`embed_shapes`), then the Chamfer through the hub on fixed held-out
pairs is compared with the identity map's Chamfer on the same pairs (ratio < 1: the flow helps).

Checkpoints (see checkpoint.py) are `last.pt` every `checkpoint_every` steps and `best.pt` at each new
best validation; resuming from `last.pt` reproduces the uninterrupted run's losses exactly (same
network, latents, Adam state, sampling generator and step).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from . import collectives
from .checkpoint import build_deformer, read_checkpoint, save_checkpoint
from .config import FlowConfig, TrainConfig
from .deformer import Deformer
from .embedding import embed_shapes
from .errors import CheckpointError, TrainingError
from .losses import chamfer, mesh_edges
from .sampling import PointBank, as_points, mirror_duplicate

#: progress(step, loss, val_ratio or None): called after every step.
ProgressFn = Callable[[int, float, float | None], None]

LAST = "last.pt"
BEST = "best.pt"


@dataclass
class TrainResult:
    """What a training run produced. Latents: {shape_id: (c,) float32} for training AND held-out shapes
    (held-out ones as fitted at the best checkpoint's validation)."""

    best_checkpoint: Path
    last_checkpoint: Path
    latents: dict[str, np.ndarray]
    train_ids: list[str]
    val_ids: list[str]
    loss_history: list[float]
    val_history: list[dict[str, Any]]
    best: dict[str, Any] | None
    steps_done: int
    seconds: float
    resumed_from: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def split_shapes(ids: list[str], val_fraction: float, seed: int) -> tuple[list[str], list[str]]:
    """Seeded train / held-out split of the sorted ids (at least 2 training shapes are kept)."""
    ids = sorted(ids)
    n = len(ids)
    n_val = int(round(val_fraction * n))
    if val_fraction > 0 and n >= 3:
        n_val = max(1, n_val)
    n_val = min(n_val, n - 2)
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(int(seed) + 7919)).tolist()
    val = sorted(ids[k] for k in perm[:n_val])
    val_set = set(val)
    return [s for s in ids if s not in val_set], val


class _EdgeBank:
    """Per training shape: the endpoints of its mesh edges, padded into (S, E_max, 6)."""

    def __init__(self, ids: list[str], meshes: Mapping[str, tuple[Any, Any]], device: torch.device):
        rows = []
        for sid in ids:
            if sid not in meshes:
                raise TrainingError(f"shape {sid!r}: edge_loss_weight > 0 but no mesh was given for it")
            verts, conn = meshes[sid]
            v = as_points(sid, verts)
            conn = torch.as_tensor(np.asarray(conn)).long()
            if conn.dim() != 2 or conn.shape[1] not in (2, 3) or conn.shape[0] == 0:
                raise TrainingError(f"shape {sid!r}: mesh needs (F, 3) faces or (E, 2) edges, got {tuple(conn.shape)}")
            if int(conn.min()) < 0 or int(conn.max()) >= v.shape[0]:
                raise TrainingError(f"shape {sid!r}: mesh indices out of range for {v.shape[0]} vertices")
            e = mesh_edges(conn) if conn.shape[1] == 3 else conn
            rows.append(torch.cat((v[e[:, 0]], v[e[:, 1]]), dim=1))
        e_max = max(r.shape[0] for r in rows)
        bank = torch.zeros(len(rows), e_max, 6)
        for k, r in enumerate(rows):
            bank[k, : r.shape[0]] = r
        self.bank = bank.to(device)
        self.counts = torch.tensor([r.shape[0] for r in rows])
        self.device = device

    def sample(self, rows: Tensor, n: int, gen: torch.Generator) -> tuple[Tensor, Tensor]:
        u = torch.rand(len(rows), n, generator=gen)
        cnt = self.counts[rows].unsqueeze(1)
        idx = (u * cnt).long().clamp_max(cnt - 1)
        flat = (rows.unsqueeze(1) * self.bank.shape[1] + idx).reshape(-1).to(self.device)
        e = self.bank.reshape(-1, 6)[flat].reshape(len(rows), n, 6)
        return e[..., :3], e[..., 3:]


class _Run:
    """Everything a run needs between steps (built fresh, or from a checkpoint)."""

    def __init__(
        self,
        cfg: TrainConfig,
        flow_cfg: FlowConfig,
        train_ids: list[str],
        val_ids: list[str],
        device: torch.device,
    ):
        self.cfg, self.flow_cfg = cfg, flow_cfg
        self.train_ids, self.val_ids = train_ids, val_ids
        self.device = device
        init = torch.Generator().manual_seed(int(cfg.seed))
        self.model = Deformer(flow_cfg, generator=init).to(device)
        z = torch.randn(len(train_ids), flow_cfg.latent_size, generator=init) * cfg.latent_init_std
        self.latents = torch.nn.Parameter(z.to(device))
        self.optimizer = self._make_optimizer()
        self.gen = torch.Generator().manual_seed(int(cfg.seed) + 104729)
        self.step = 0
        self.loss_history: list[float] = []
        self.val_history: list[dict[str, Any]] = []
        self.best: dict[str, Any] | None = None
        self.val_latents: Tensor | None = None
        self.best_val_latents: Tensor | None = None
        # Data-parallel hooks (_impl/collectives.py): this process's shard, and the loss's one call of the network
        # (Deformer.forward; through DDP when data-parallel).
        self.shard: collectives.Shard = collectives.SINGLE
        self.net = self.model.forward

    def _make_optimizer(self) -> torch.optim.Adam:
        return torch.optim.Adam(
            [
                {"params": list(self.model.parameters()), "lr": self.cfg.lr_net},
                {"params": [self.latents], "lr": self.cfg.lr_latents},
            ]
        )

    def payload(self, val_latents: Tensor | None) -> dict[str, Any]:
        return {
            "step": self.step,
            "flow_config": json.dumps(self.flow_cfg.to_dict()),
            "train_config": json.dumps(self.cfg.to_dict()),
            "model": {k: v.detach().cpu() for k, v in self.model.state_dict().items()},
            "train_ids": list(self.train_ids),
            "latents": self.latents.detach().cpu().clone(),
            "val_ids": list(self.val_ids),
            "val_latents": None if val_latents is None else val_latents.detach().cpu().clone(),
            "optimizer": self.optimizer.state_dict(),
            "rng": self.gen.get_state(),
            "loss_history": torch.tensor(self.loss_history, dtype=torch.float64),
            "val_history": [dict(v) for v in self.val_history],
            "best": None if self.best is None else dict(self.best),
        }

    def restore(self, data: dict[str, Any], path: Path) -> None:
        """Replace the whole state by the checkpoint's (built aside first: nothing partial on failure)."""
        model = build_deformer(self.flow_cfg, data["model"], path, self.device)
        latents = torch.nn.Parameter(data["latents"].to(self.device, torch.float32))
        old_model, old_lat = self.model, self.latents
        self.model, self.latents = model, latents
        opt = self._make_optimizer()
        try:
            opt.load_state_dict(data["optimizer"])
            gen = torch.Generator()
            gen.set_state(data["rng"])
        except (ValueError, KeyError, RuntimeError, TypeError) as exc:
            self.model, self.latents = old_model, old_lat
            raise CheckpointError(f"{path}: optimizer or RNG state does not match the model ({exc})") from exc
        self.optimizer, self.gen = opt, gen
        self.step = int(data["step"])
        hist = data["loss_history"]
        self.loss_history = [float(v) for v in (hist.tolist() if isinstance(hist, Tensor) else hist)]
        self.val_history = [dict(v) for v in data["val_history"]]
        self.best = None if data["best"] is None else dict(data["best"])
        self.val_latents = data["val_latents"]
        if self.best is not None and (path.parent / BEST).is_file():
            try:
                self.best_val_latents = read_checkpoint(path.parent / BEST)["val_latents"]
            except CheckpointError:
                self.best_val_latents = None


def _check_resume(
    data: dict[str, Any],
    path: Path,
    cfg: TrainConfig,
    flow_cfg: FlowConfig,
    train_ids: list[str],
    val_ids: list[str],
) -> None:
    def diff(a: dict, b: dict) -> list[str]:
        return sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))

    d_flow = diff(data["flow_cfg"].to_dict(), flow_cfg.to_dict())
    d_train = diff(data["train_cfg"].identity_dict(), cfg.identity_dict())
    if d_flow or d_train:
        raise CheckpointError(
            f"{path}: checkpoint was trained with another configuration (flow fields {d_flow}, "
            f"train fields {d_train}); use another out_dir or resume=False"
        )
    if list(data["train_ids"]) != train_ids or list(data["val_ids"]) != val_ids:
        new = sorted(set(train_ids + val_ids) - set(data["train_ids"]) - set(data["val_ids"]))
        gone = sorted((set(data["train_ids"]) | set(data["val_ids"])) - set(train_ids + val_ids))
        raise CheckpointError(
            f"{path}: checkpoint was trained on other shapes (new {new[:5]}, missing {gone[:5]}); "
            f"use another out_dir or resume=False"
        )


def _val_pairs(train_ids: list[str], val_ids: list[str], n_pairs: int, seed: int) -> list[tuple[str, str]]:
    """Fixed held-out pairs: among held-out shapes when there are >= 2, else held-out x training."""
    gen = torch.Generator().manual_seed(int(seed) + 15485863)
    if len(val_ids) >= 2:
        cand = [(a, b) for i, a in enumerate(val_ids) for b in val_ids[i + 1 :]]
    else:
        cand = [(a, b) for a in val_ids for b in train_ids]
    order = torch.randperm(len(cand), generator=gen).tolist()
    return [cand[k] for k in order[:n_pairs]]


def _sample_pairs(n: int, count: int, gen: torch.Generator) -> tuple[Tensor, Tensor]:
    i = torch.randint(n, (count,), generator=gen)
    j = (i + 1 + torch.randint(n - 1, (count,), generator=gen)) % n  # j != i
    return i, j


def _step_loss(run: _Run, bank: PointBank, edges: _EdgeBank | None) -> tuple[Tensor, Tensor]:
    """(data loss: Chamfer [+ edge term], the recorded figure; objective: data loss + hub and latent priors)."""
    cfg, gen = run.cfg, run.gen
    i, j = _sample_pairs(len(run.train_ids), cfg.batch_pairs, gen)
    rows = torch.cat((i, j))
    axis = run.flow_cfg.symmetry_axis
    if cfg.symmetric_duplication:
        half = cfg.points_per_shape // 2
        xs = mirror_duplicate(bank.sample(rows, half, gen), axis)
    else:
        xs = bank.sample(rows, cfg.points_per_shape, gen)
    b = cfg.batch_pairs
    targets = torch.cat((xs[b:], xs[:b]))  # row i -> X_j, row j -> X_i
    z_src = run.latents[rows.to(run.device)]
    z_dst = torch.cat((z_src[b:], z_src[:b]))
    n = xs.shape[1]
    state, ea, eb = xs, None, None
    if edges is not None:
        ea, eb = edges.sample(rows, cfg.edges_per_shape, gen)
        state = torch.cat((xs, ea, eb), dim=1)  # edge endpoints ride along in the same solve
    # Data-parallel: every rank drew the whole global batch (the same generator) and keeps its pairs.
    state, targets, z_src, z_dst, xs, ea, eb = run.shard.rows(b, state, targets, z_src, z_dst, xs, ea, eb)
    hub = None
    if cfg.hub_displacement_weight > 0:
        out, hub = run.net(state, z_src, z_dst, with_hub=True)  # the pair and its first leg, in one call
    else:
        out = run.net(state, z_src, z_dst)
    # Mean over pairs of C(Phi_ij X_i, X_j) + C(X_i, Phi_ji X_j) (Chamfer is symmetric in its arguments).
    loss = 2.0 * chamfer(out[:, :n], targets, cfg.chamfer).mean()
    if edges is not None:
        e = cfg.edges_per_shape
        da = out[:, n : n + e] - out[:, n + e :]
        before = torch.linalg.vector_norm(ea - eb, dim=-1)
        loss = loss + cfg.edge_loss_weight * (torch.linalg.vector_norm(da, dim=-1) - before).abs().mean()
    objective = loss
    if hub is not None:
        # Mean squared distance each point travels to the hub: the hub becomes the shape the collection is
        # closest to (an atlas), not wherever the legs happen to meet.
        objective = objective + cfg.hub_displacement_weight * ((hub[:, :n] - xs) ** 2).sum(-1).mean()
    if cfg.latent_reg > 0:
        objective = objective + cfg.latent_reg * (z_src * z_src).sum(-1).mean()
    return loss, objective


class _Validator:
    """Held-out scoring with fixed pairs and fixed point subsets (comparable across validations)."""

    def __init__(self, run: _Run, points: Mapping[str, Tensor]):
        cfg = run.cfg
        self.run = run
        self.points = points
        self.pairs = _val_pairs(run.train_ids, run.val_ids, cfg.val_pairs, cfg.seed)
        # Training pairs scored the same way (with their trained latents): a diagnostic of over-fitting,
        # never used to choose the best checkpoint.
        gen_pairs = torch.Generator().manual_seed(int(cfg.seed) + 49979687)
        i, j = _sample_pairs(len(run.train_ids), cfg.val_pairs, gen_pairs)
        self.train_pairs = [(run.train_ids[a], run.train_ids[b]) for a, b in zip(i.tolist(), j.tolist(), strict=True)]
        ids = sorted({s for p in self.pairs + self.train_pairs for s in p})
        gen = torch.Generator().manual_seed(int(cfg.seed) + 32452843)
        # Fixed subsets without replacement, the same size for all (so that pairs stack into one batch).
        n = min([cfg.val_points] + [points[s].shape[0] for s in ids])
        self.subsets = {}
        for sid in ids:
            p = points[sid]
            self.subsets[sid] = p[torch.randperm(p.shape[0], generator=gen)[:n]].to(run.device)

    def __call__(self) -> tuple[dict[str, Any], Tensor]:
        run, cfg = self.run, self.run.cfg
        t0 = time.perf_counter()
        train_lat = {sid: run.latents[k].detach() for k, sid in enumerate(run.train_ids)}
        emb = embed_shapes(
            run.model,
            train_lat,
            {s: self.points[s] for s in run.train_ids},
            {s: self.points[s] for s in run.val_ids},
            cfg.embedding(seed=int(cfg.seed) * 1000003 + run.step),
            score=False,
        )
        lat = {**train_lat, **{s: v.to(run.device) for s, v in emb.latents.items()}}
        c_flow, c_id = self._score(self.pairs, lat)
        t_flow, t_id = self._score(self.train_pairs, lat)
        val_lat = torch.stack([emb.latents[s] for s in run.val_ids])
        rec = {
            "step": run.step,
            "chamfer": c_flow,
            "identity": c_id,
            "ratio": c_flow / c_id if c_id > 0 else float("nan"),
            "train_ratio": t_flow / t_id if t_id > 0 else float("nan"),
            "fit_loss": emb.losses[-1] if emb.losses else float("nan"),
            "seconds": time.perf_counter() - t0,
        }
        return rec, val_lat

    @torch.no_grad()
    def _score(self, pairs: list[tuple[str, str]], lat: Mapping[str, Tensor]) -> tuple[float, float]:
        """Mean over pairs of C(Phi_ab X_a, X_b) + C(X_a, Phi_ba X_b), and the same for the identity map."""
        cfg = self.run.cfg
        xa = torch.stack([self.subsets[a] for a, _ in pairs])
        xb = torch.stack([self.subsets[b] for _, b in pairs])
        za = torch.stack([lat[a] for a, _ in pairs])
        zb = torch.stack([lat[b] for _, b in pairs])
        out = self.run.model.pair(torch.cat((xa, xb)), torch.cat((za, zb)), torch.cat((zb, za)))
        tgt = torch.cat((xb, xa))
        c_flow = float(chamfer(out, tgt, cfg.chamfer).mean()) * 2.0
        c_id = float(chamfer(torch.cat((xa, xb)), tgt, cfg.chamfer).mean()) * 2.0
        return c_flow, c_id


def train_deformation_space(
    shapes: Mapping[str, np.ndarray],
    cfg: TrainConfig,
    flow_cfg: FlowConfig,
    out_dir: str | Path,
    resume: bool = True,
    progress: ProgressFn | None = None,
    meshes: Mapping[str, tuple[Any, Any]] | None = None,
) -> TrainResult:
    """Train a deformation space over `shapes` {shape_id: (N_i, 3) float32 surface points}.

    out_dir receives last.pt (every cfg.checkpoint_every steps and at the end) and best.pt (best held-out
    Chamfer; the final state when nothing is held out). resume: continue from out_dir/last.pt when present
    (its configuration and shapes must match; `steps` may be raised). meshes {shape_id: (vertices (V, 3),
    faces (F, 3) or edges (E, 2))}: needed for the edge-length loss (cfg.edge_loss_weight > 0).
    Raises TrainingError on bad input or a non-finite loss (last.pt then holds the last good state),
    CheckpointError on a corrupt or mismatched checkpoint.
    Inside a torch.distributed process group (torchrun: `python -m shapeflow_model.distributed`), each rank
    trains its share of every global batch, data-parallel (distributed.py); without one, one process.
    """
    t_start = time.perf_counter()
    points, train_ids, val_ids = _training_inputs(shapes, cfg, flow_cfg)
    shard = collectives.shard_for(cfg)  # one process: SINGLE, and every hook below is the identity
    run = _Run(cfg, flow_cfg, train_ids, val_ids, shard.train_device(cfg.device))
    out_dir = Path(out_dir)
    resumed_from = _resume(run, out_dir / LAST) if resume else None
    run.shard, run.net = shard, shard.wrap(run.model)
    loop = _Loop(run, out_dir, points, meshes, resumed_from)
    stopped_early = loop.train(t_start, progress)
    loop.finish()
    return TrainResult(
        best_checkpoint=loop.best_path,
        last_checkpoint=loop.last_path,
        latents=_final_latents(run),
        train_ids=train_ids,
        val_ids=val_ids,
        loss_history=list(run.loss_history),
        val_history=list(run.val_history),
        best=run.best,
        steps_done=run.step,
        seconds=time.perf_counter() - t_start,
        resumed_from=resumed_from,
        extra={"stopped_early": stopped_early},
    )


def _training_inputs(
    shapes: Mapping[str, np.ndarray], cfg: TrainConfig, flow_cfg: FlowConfig
) -> tuple[dict[str, Tensor], list[str], list[str]]:
    """(every shape's points, the training ids, the held-out ids); TrainingError on input that cannot train."""
    if len(shapes) < 2:
        raise TrainingError(f"training needs at least 2 shapes, got {len(shapes)}")
    points = {str(sid): as_points(str(sid), p) for sid, p in shapes.items()}
    if cfg.symmetric_duplication and flow_cfg.symmetry_plane is None:
        raise TrainingError("symmetric_duplication needs a FlowConfig.symmetry_plane to mirror about")
    train_ids, val_ids = split_shapes(list(points), cfg.val_fraction, cfg.seed)
    return points, train_ids, val_ids


def _resume(run: _Run, last_path: Path) -> int | None:
    """The run restored from `last_path` when it is there (its configuration and shapes checked against the
    run's): the step it had reached; None when there is nothing to resume."""
    if not last_path.exists():
        return None
    data = read_checkpoint(last_path)
    _check_resume(data, last_path, run.cfg, run.flow_cfg, run.train_ids, run.val_ids)
    run.restore(data, last_path)
    return run.step


class _Loop:
    """The training loop of a run: its batches (points, and edges for the edge loss), its updates, its
    held-out validation and its checkpoints (last.pt, best.pt; rank 0 alone writes)."""

    def __init__(self, run: _Run, out_dir: Path, points, meshes, resumed_from: int | None):
        cfg, device = run.cfg, run.device
        self.run, self.shard = run, run.shard
        self.last_path, self.best_path = out_dir / LAST, out_dir / BEST
        self.save = self.shard.writer(save_checkpoint)  # rank 0 alone writes
        self.bank = PointBank(run.train_ids, points, device)
        self.edges = None
        if cfg.edge_loss_weight > 0:
            if meshes is None:
                raise TrainingError("edge_loss_weight > 0 needs meshes (vertices and faces or edges per shape)")
            self.edges = _EdgeBank(run.train_ids, meshes, device)
        self.validator = _Validator(run, points) if run.val_ids else None
        self.params = list(run.model.parameters()) + [run.latents]
        self.resumed_from = self.saved_step = resumed_from

    def checkpoint(self) -> None:
        self.save(self.last_path, self.run.payload(self.run.val_latents))
        self.saved_step = self.run.step

    def validate(self) -> None:
        run = self.run
        rec, val_lat = self.shard.on_writer(self.validator)  # rank 0 validates, the others wait for its result
        run.val_history.append(rec)
        run.val_latents = val_lat
        if run.best is None or rec["chamfer"] < run.best["chamfer"]:
            run.best = dict(rec)
            run.best_val_latents = val_lat
            self.save(self.best_path, run.payload(val_lat))

    def update(self) -> None:
        """One step: the global batch's loss (recorded), its gradients (checked finite), the learning rates of
        the schedule, the optimizer's step."""
        run, cfg = self.run, self.run.cfg
        loss, objective = _step_loss(run, self.bank, self.edges)
        step = run.step + 1
        # The global batch's figures (every rank's): the data loss recorded, and the objective.
        total, total_objective = self.shard.mean(torch.stack((loss.detach(), objective.detach())))
        if not bool(torch.isfinite(total_objective)):
            raise TrainingError(
                f"non-finite loss {float(total_objective)} at step {step}; "
                f"{self.last_path} keeps the last good state (step {self.saved_step})"
            )
        run.optimizer.zero_grad(set_to_none=True)
        objective.backward()
        self.shard.average_grads(run.latents)  # as DDP averaged the network's
        gnorm = torch.nn.utils.clip_grad_norm_(self.params, float("inf"))
        if not bool(torch.isfinite(gnorm)):
            raise TrainingError(
                f"non-finite gradient at step {step}; {self.last_path} keeps the last good state "
                f"(step {self.saved_step})"
            )
        factor = cfg.lr_factor(run.step)
        for group, base in zip(run.optimizer.param_groups, (cfg.lr_net, cfg.lr_latents), strict=True):
            group["lr"] = base * factor
        run.optimizer.step()
        run.step = step
        run.loss_history.append(float(total))

    def train(self, t_start: float, progress: ProgressFn | None) -> bool:
        """Steps up to cfg.steps (or the time budget: then True), validating and checkpointing on schedule."""
        run, cfg = self.run, self.run.cfg
        while run.step < cfg.steps:
            self.update()
            step = run.step
            over_time = cfg.max_seconds is not None and self.shard.any(time.perf_counter() - t_start >= cfg.max_seconds)
            final = step == cfg.steps or over_time
            val_ratio = None
            if self.validator is not None and ((cfg.val_every and step % cfg.val_every == 0) or final):
                self.validate()
                val_ratio = run.val_history[-1]["ratio"]
            if step % cfg.checkpoint_every == 0 or final:
                self.checkpoint()
            if progress is not None:
                progress(step, run.loss_history[-1], val_ratio)
            if over_time:
                return True
        return False

    def finish(self) -> None:
        """last.pt and best.pt both there, and a validation record, whatever the loop did."""
        if not self.last_path.exists() or self.resumed_from == self.run.step:
            self.checkpoint()  # nothing to do (already trained that far): make sure last.pt is there
        if self.validator is None:
            # Nothing held out: the final state stands in as "best" (never chosen on training pairs).
            self.save(self.best_path, self.run.payload(None))
        elif self.run.best is None:
            self.validate()


def _final_latents(run: _Run) -> dict[str, np.ndarray]:
    """The training shapes' latents, and the held-out shapes' fitted at the best validation (else the last)."""
    latents = {sid: run.latents[k].detach().cpu().numpy().astype(np.float32) for k, sid in enumerate(run.train_ids)}
    best_val = run.best_val_latents if run.best_val_latents is not None else run.val_latents
    if best_val is not None:
        latents.update({sid: best_val[k].cpu().numpy().astype(np.float32) for k, sid in enumerate(run.val_ids)})
    return latents


def identity_chamfer(a: Tensor, b: Tensor, kind: str = "squared") -> float:
    """Chamfer of the identity map between two point sets (N, 3), (M, 3): the floor a flow must beat."""
    return float(chamfer(a.unsqueeze(0), b.unsqueeze(0), kind)[0])
