"""Reconstruction by retrieval and deformation (docs/MODEL.md "Using the space"), batched over observations.

For new observations (point clouds in the shapes' normalised frame):
  1. embed them all at once into the trained space (`embed_shapes`: only their latents are optimised,
     N(0, 1e-4) start, Adam 1e-2, 30 iterations);
  2. retrieve for each the top-k training shapes nearest its latent (`nearest_to_latent`), or, with
     retrieval="fit", the k whose templates deformed to its latent lie nearest its points;
  3. optionally fine-tune, per observation, a COPY of the network together with the observation's latent
     and the retrieved shapes' latents on those k shapes (30 iterations, Adam 1e-3 as the reference code),
     so the trained model is never changed;
  4. deform the retrieved template meshes to the observation's latent (Phi_i->n) and rank them by the
     Chamfer-L1 of the deformed template's surface samples to the observed points, best first.

Steps 1 and 4 run every observation (and every candidate) in shared solves; step 3 is one batched solve
of 2k rows per iteration and observation, since each observation has its own copy of the network.
Also here: `nearest_by_chamfer` (the retrieval baseline in point space) and `noisy_observation` (the
paper's sparse noisy input).
"""

from __future__ import annotations

import copy
import dataclasses
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor

from .config import CHAMFER_KINDS, ConfigError, EmbedConfig, load_config
from .deformer import Deformer
from .embedding import embed_shapes
from .errors import TrainingError
from .latents import nearest_to_latent
from .losses import chamfer
from .sampling import PointBank, as_points

#: retrieval modes of ReconstructConfig.retrieval.
RETRIEVALS: tuple[str, ...] = ("latent", "fit")

#: progress(stage, done, total): stage is "embed", "finetune" or "deform".
ProgressFn = Callable[[str, int, int], None]


@dataclass(frozen=True)
class ReconstructConfig:
    """How new observations are embedded, fine-tuned on their retrieved shapes and turned into meshes."""

    # Training shapes retrieved per observation, deformed and ranked.
    top_k: int = 5
    # How they are retrieved: "latent" (the paper: the top_k nearest the embedded latent) or "fit" (every
    # template deformed to the embedded latent, the top_k nearest the input points by Chamfer-L1 kept).
    # "fit" costs one more batched solve over all templates; it does not trust latent distances, which a
    # briefly trained space embeds new shapes too roughly for (see experiments/results/reconstruction.md).
    retrieval: str = "latent"
    # Adam iterations of the embedding (only the new latents move), its learning rate and N(0, std^2) start.
    embed_iterations: int = 30
    embed_lr: float = 1e-2
    embed_init_std: float = 1e-4
    # Training shapes each observation is compared with per embedding iteration (the reference code: 4).
    embed_refs: int = 4
    # At most this many training shapes are drawn once as the embedding's reference pool.
    ref_pool: int = 32
    # Points sampled per shape (observation and reference) in each embedding / fine-tuning iteration.
    points_per_shape: int = 512
    # Fine-tuning iterations per observation on its retrieved shapes (0: no fine-tuning).
    finetune_iterations: int = 30
    # Adam learning rate of the fine-tuning (network copy, observation latent, retrieved latents).
    finetune_lr: float = 1e-3
    # Surface points of each template deformed with its mesh to rank the candidates.
    rank_points: int = 2048
    # Chamfer of the embedding and fine-tuning objectives: "squared" (as in training) or "l1".
    chamfer: str = "squared"
    # Rows (candidate templates) per deformation solve, to bound memory.
    deform_rows: int = 64
    # Seed of the embedding's start and of all point sampling.
    seed: int = 0

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        # docs/MODEL.md: embed 30 iterations, top-5, fine-tune 30 iterations.
        "paper": {},
        # Retrieval and deformation with the trained network as it is.
        "no_finetune": {"finetune_iterations": 0},
    }

    def __post_init__(self) -> None:
        for name in ("top_k", "embed_refs", "ref_pool", "points_per_shape", "rank_points", "deform_rows"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"ReconstructConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("embed_iterations", "finetune_iterations", "seed"):
            if int(getattr(self, name)) < 0:
                raise ConfigError(f"ReconstructConfig.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("embed_lr", "embed_init_std", "finetune_lr"):
            if not float(getattr(self, name)) > 0:
                raise ConfigError(f"ReconstructConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.retrieval not in RETRIEVALS:
            raise ConfigError(
                f"ReconstructConfig.retrieval: unknown mode {self.retrieval!r}; valid are {list(RETRIEVALS)}"
            )
        if self.chamfer not in CHAMFER_KINDS:
            raise ConfigError(
                f"ReconstructConfig.chamfer: unknown kind {self.chamfer!r}; valid are {list(CHAMFER_KINDS)}"
            )

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ReconstructConfig:
        return load_config(cls, data, cls.__name__)

    def embedding(self) -> EmbedConfig:
        """The batched embedding of the observations (the network frozen)."""
        return EmbedConfig(
            iterations=self.embed_iterations,
            lr=self.embed_lr,
            init_std=self.embed_init_std,
            refs=self.embed_refs,
            ref_pool=self.ref_pool,
            points_per_shape=self.points_per_shape,
            chamfer=self.chamfer,
            seed=self.seed,
        )

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> ReconstructConfig:
        if name not in cls.PRESETS:
            raise ConfigError(f"ReconstructConfig: unknown preset {name!r}; valid are {sorted(cls.PRESETS)}")
        return cls.from_dict({**cls.PRESETS[name], **overrides})

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def replace(self, **changes: Any) -> ReconstructConfig:
        return dataclasses.replace(self, **changes)


@dataclass
class Template:
    """A training shape as a reconstruction candidate: its mesh and surface samples (normalised frame)."""

    vertices: np.ndarray  # (V, 3)
    faces: np.ndarray  # (F, 3) int
    points: np.ndarray  # (P, 3) surface samples, deformed with the mesh to rank it


@dataclass
class Candidate:
    """One retrieved template deformed to an observation."""

    template_id: str
    vertices: np.ndarray  # (V, 3) float32, the template's vertices deformed to the observation
    faces: np.ndarray  # (F, 3) int64, the template's faces (connectivity is kept)
    fit: float  # symmetric Chamfer-L1 of the deformed template samples to the observed points
    latent_distance: float  # ||z_template - z_observation|| (embedding latents, before fine-tuning)


@dataclass
class Reconstruction:
    """What `reconstruct` made of one observation. `candidates` are best first (lowest `fit`)."""

    observation_id: str
    latent: np.ndarray  # (c,) embedded latent (before fine-tuning)
    retrieved: list[str]  # the top-k training shapes retrieved (latent distance or fit order, best first)
    candidates: list[Candidate]
    fine_tuned: bool
    embed_loss: float  # the batch's mean embedding objective at the last iteration
    finetune_losses: list[float] = field(default_factory=list)
    latent_finetuned: np.ndarray | None = None  # (c,) after fine-tuning, when it ran
    seconds: float = 0.0  # this observation's share of the batch's embedding plus its own work

    @property
    def best(self) -> Candidate:
        return self.candidates[0]


def noisy_observation(points: np.ndarray, n: int = 300, sigma: float = 0.005, seed: int = 0) -> np.ndarray:
    """The paper's input: `n` of the surface `points` (N, 3) drawn without replacement (with, if N < n),
    plus isotropic Gaussian noise of std `sigma` (unit-cube units; reference code 0.005, paper text 0.05)."""
    pts = np.asarray(points, dtype=np.float64)
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(pts), size=int(n), replace=len(pts) < int(n))
    return (pts[idx] + rng.normal(scale=float(sigma), size=(int(n), 3))).astype(np.float32)


def _pad_rows(sets: list[np.ndarray]) -> tuple[np.ndarray, list[int]]:
    """Stack point sets (N_k, 3) into (K, N_max, 3), padding by repeating each set's first point."""
    sizes = [len(s) for s in sets]
    out = np.empty((len(sets), max(sizes), 3), dtype=np.float32)
    for row, s in enumerate(sets):
        out[row, : len(s)] = s
        out[row, len(s) :] = s[0]
    return out, sizes


def _subsample(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """At most n of the points, drawn without replacement (all of them when there are fewer)."""
    pts = np.asarray(points, dtype=np.float32)
    if len(pts) <= n:
        return pts
    return pts[np.sort(rng.choice(len(pts), size=n, replace=False))]


def _fixed_size(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Exactly n of the points: without replacement when there are enough, else with."""
    pts = np.asarray(points, dtype=np.float32)
    return pts[rng.choice(len(pts), size=n, replace=len(pts) < n)]


@torch.no_grad()
def nearest_by_chamfer(
    observations: Mapping[str, np.ndarray],
    train_points: Mapping[str, np.ndarray],
    n_points: int = 2048,
    seed: int = 0,
) -> dict[str, tuple[str, float]]:
    """Baseline retrieval in point space: for each observation {id: (M, 3)}, the training shape whose
    surface points (a seeded subset of `n_points`) have the smallest symmetric Chamfer-L1 to it.

    Returns {observation_id: (training shape id, Chamfer-L1)}; ties go to the first id in sorted order.
    """
    ids = sorted(train_points)
    if not ids:
        raise TrainingError("nearest_by_chamfer: no training shapes given")
    rng = np.random.default_rng(seed)
    bank = torch.as_tensor(np.stack([_fixed_size(as_points(s, train_points[s]).numpy(), n_points, rng) for s in ids]))
    out = {}
    for oid, pts in observations.items():
        x = as_points(oid, pts)
        d = chamfer(x.unsqueeze(0).expand(len(ids), -1, -1), bank, "l1")
        k = int(torch.argmin(d))
        out[oid] = (ids[k], float(d[k]))
    return out


def _finetune(
    model: Deformer,
    z_obs: Tensor,
    z_refs: Tensor,
    ref_bank: PointBank,
    obs_points: Tensor,
    cfg: ReconstructConfig,
    gen: torch.Generator,
) -> tuple[Deformer, Tensor, Tensor, list[float]]:
    """Fine-tune a copy of the network, the observation latent (c,) and the k retrieved latents (k, c) on
    C(Phi_ni(X_n), X_i) + C(X_n, Phi_in(X_i)) over the k shapes. Returns (copy, z_obs, z_refs, losses)."""
    net = copy.deepcopy(model)
    for p in net.parameters():
        p.requires_grad_(True)
    z_n = torch.nn.Parameter(z_obs.detach().clone())
    z_r = torch.nn.Parameter(z_refs.detach().clone())
    opt = torch.optim.Adam([*net.parameters(), z_n, z_r], lr=cfg.finetune_lr)
    k = z_r.shape[0]
    obs_bank = PointBank(["obs"], {"obs": obs_points}, ref_bank.device)
    dtype = next(net.parameters()).dtype
    losses = []
    for _ in range(cfg.finetune_iterations):
        x_r = ref_bank.sample(torch.arange(k), cfg.points_per_shape, gen).to(dtype)
        x_n = obs_bank.sample(torch.zeros(k, dtype=torch.long), cfg.points_per_shape, gen).to(dtype)
        zn = z_n.unsqueeze(0).expand(k, -1)
        out = net.pair(torch.cat((x_r, x_n)), torch.cat((z_r, zn)), torch.cat((zn, z_r)))
        # Row i: X_i deformed to the observation; row k + i: the observation deformed to X_i.
        loss = chamfer(out, torch.cat((x_n, x_r)), cfg.chamfer).mean() * 2.0
        if not bool(torch.isfinite(loss)):
            raise TrainingError(f"fine-tuning: non-finite objective after {len(losses)} iterations")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    net.eval()
    for p in net.parameters():
        p.requires_grad_(False)
    return net, z_n.detach(), z_r.detach(), losses


@torch.no_grad()
def _deform_rows(model: Deformer, states: np.ndarray, z_src: Tensor, z_dst: Tensor, rows_per_solve: int) -> np.ndarray:
    dev = model.device
    dtype = next(model.parameters()).dtype
    out = np.empty_like(states)
    for lo in range(0, len(states), rows_per_solve):
        sl = slice(lo, lo + rows_per_solve)
        x = torch.as_tensor(states[sl]).to(dev, dtype)
        out[sl] = model.pair(x, z_src[sl].to(dev, dtype), z_dst[sl].to(dev, dtype)).cpu().numpy()
    return out


@dataclass
class Embedding:
    """Latents of observations embedded together: {id: (c,) float32}, the last iteration's mean
    objective and the wall time of the whole batch."""

    latents: dict[str, np.ndarray]
    loss: float
    seconds: float


def embed_observations(
    model: Deformer,
    train_latents: Mapping[str, Any],
    train_points: Mapping[str, np.ndarray],
    observations: Mapping[str, Any],
    cfg: ReconstructConfig | None = None,
) -> Embedding:
    """Embed all observations {id: (M, 3)} in one batched fit (`embed_shapes`, network frozen)."""
    cfg = cfg or ReconstructConfig()
    started = time.perf_counter()
    ref_ids = [sid for sid in train_latents if sid in train_points]
    emb = embed_shapes(
        model,
        {sid: torch.as_tensor(train_latents[sid]).reshape(-1) for sid in ref_ids},
        {sid: train_points[sid] for sid in ref_ids},
        dict(observations),
        cfg.embedding(),
        score=False,
    )
    latents = {oid: v.detach().cpu().numpy().astype(np.float32) for oid, v in emb.latents.items()}
    loss = emb.losses[-1] if emb.losses else float("nan")
    return Embedding(latents, loss, time.perf_counter() - started)


def reconstruct(
    model: Deformer,
    train_latents: Mapping[str, Any],
    train_points: Mapping[str, np.ndarray],
    templates: Mapping[str, Template],
    observations: Mapping[str, np.ndarray],
    cfg: ReconstructConfig | None = None,
    progress: ProgressFn | None = None,
    embedding: Embedding | None = None,
) -> dict[str, Reconstruction]:
    """Reconstruct every observation {id: (M, 3) points} as deformed training templates, best first.

    Retrieval per `cfg.retrieval`: "latent" (the paper) or "fit" (see ReconstructConfig).
    train_latents {id: (c,)} and train_points {id: (N, 3)}: the training shapes (embedding references);
    templates {id: Template}: the retrievable ones (ids that also have a latent). `embedding`: latents
    from `embed_observations` to reuse (e.g. with and without fine-tuning); embedded here when None.
    The model is not modified (fine-tuning works on copies). Returns {observation_id: Reconstruction}.
    """
    cfg = cfg or ReconstructConfig()
    if not observations:
        return {}
    pool = sorted(sid for sid in templates if sid in train_latents)
    if not pool:
        raise TrainingError("reconstruct: no template has a latent code in the trained model")
    obs_ids = list(observations)
    obs_pts = {oid: as_points(oid, observations[oid]) for oid in obs_ids}
    if embedding is None:
        embedding = embed_observations(model, train_latents, train_points, obs_pts, cfg)
        if progress is not None:
            progress("embed", len(obs_ids), len(obs_ids))
    missing = [oid for oid in obs_ids if oid not in embedding.latents]
    if missing:
        raise TrainingError(f"reconstruct: the given embedding has no latent for {missing[:5]}")
    lat_np = {
        sid: np.asarray(torch.as_tensor(train_latents[sid]).detach().cpu(), np.float32).reshape(-1) for sid in pool
    }
    rng = np.random.default_rng(cfg.seed)
    tpl_points = {sid: _subsample(templates[sid].points, cfg.rank_points, rng) for sid in pool}
    ranking = _Ranking(templates, tpl_points, obs_pts, lat_np, cfg, embedding.loss)
    plans = ranking.retrieve(model, embedding, obs_ids)
    embed_share = embedding.seconds / max(1, len(embedding.latents))
    if cfg.finetune_iterations > 0:
        gen = torch.Generator().manual_seed(int(cfg.seed) + 7)
        results = ranking.finetuned(model, plans, train_points, embed_share, gen, progress)
    else:
        results = ranking.deformed(model, plans, embed_share, progress)
    return {oid: results[oid] for oid in obs_ids}


@dataclass
class _Ranking:
    """What retrieving and ranking an observation's candidates needs: the templates and their sampled points,
    the observations' points, the pool's latents, the config and the embedding's loss (recorded with each)."""

    templates: Mapping[str, Template]
    tpl_points: Mapping[str, np.ndarray]
    obs_pts: Mapping[str, Tensor]
    lat_np: Mapping[str, np.ndarray]
    cfg: ReconstructConfig
    embed_loss: float

    def rank(self, net: Deformer, plans: list[dict[str, Any]], z_src: Tensor, z_dst: Tensor) -> list[Reconstruction]:
        args = (self.templates, self.tpl_points, self.obs_pts, self.lat_np, self.cfg, self.embed_loss)
        return _rank_many(net, plans, z_src, z_dst, *args)

    def rank_as_embedded(self, model: Deformer, plans: list[dict[str, Any]]) -> list[Reconstruction]:
        """Each plan's retrieved templates deformed to its embedded latent with the network as it is."""
        z_src = torch.stack([torch.as_tensor(self.lat_np[s]) for p in plans for s in p["retrieved"]])
        z_dst = torch.stack([torch.as_tensor(p["z"]) for p in plans for _ in p["retrieved"]])
        return self.rank(model, plans, z_src, z_dst)

    def retrieve(self, model: Deformer, embedding: Embedding, obs_ids: list[str]) -> list[dict[str, Any]]:
        """Per observation: its latent and the templates retrieved for it (`cfg.retrieval`: the top_k nearest
        in latent space, or every template deformed to it and the top_k best fits kept)."""
        k = min(self.cfg.top_k, len(self.lat_np))
        plans = []
        for oid in obs_ids:
            z = np.asarray(embedding.latents[oid], dtype=np.float32).reshape(-1)
            order = nearest_to_latent(self.lat_np, z, k if self.cfg.retrieval == "latent" else len(self.lat_np))
            plans.append({"id": oid, "z": z, "retrieved": [str(s) for s in order]})
        if self.cfg.retrieval == "fit":  # one batched pass over every template
            for plan, rec in zip(plans, self.rank_as_embedded(model, plans), strict=True):
                plan["retrieved"] = [c.template_id for c in rec.candidates[:k]]
        return plans

    def finetuned(self, model, plans, train_points, embed_share: float, gen, progress) -> dict[str, Reconstruction]:
        """Per observation: a copy of the network fine-tuned on its retrieved shapes, its candidates ranked."""
        dev, dtype = model.device, next(model.parameters()).dtype
        results = {}
        for n, plan in enumerate(plans):
            started = time.perf_counter()
            ref_bank = PointBank(plan["retrieved"], train_points, dev)
            z_refs = torch.stack([torch.as_tensor(self.lat_np[s]) for s in plan["retrieved"]]).to(dev, dtype)
            z_obs = torch.as_tensor(plan["z"]).to(dev, dtype)
            obs = self.obs_pts[plan["id"]].to(dev)
            net, zn, zr, losses = _finetune(model, z_obs, z_refs, ref_bank, obs, self.cfg, gen)
            (rec,) = self.rank(net, [plan], zr, zn.unsqueeze(0).expand(len(zr), -1))
            rec.fine_tuned, rec.finetune_losses = True, losses
            rec.latent_finetuned = zn.cpu().numpy().astype(np.float32)
            rec.seconds = embed_share + time.perf_counter() - started
            results[plan["id"]] = rec
            if progress is not None:
                progress("finetune", n + 1, len(plans))
        return results

    def deformed(self, model, plans, embed_share: float, progress) -> dict[str, Reconstruction]:
        """Every observation's candidates deformed with the network as it is (one batched pass), ranked."""
        started = time.perf_counter()
        recs = self.rank_as_embedded(model, plans)
        share = (time.perf_counter() - started) / len(plans)
        for rec in recs:
            rec.seconds = embed_share + share
        if progress is not None:
            progress("deform", len(plans), len(plans))
        return {rec.observation_id: rec for rec in recs}


def _rank_many(
    model: Deformer,
    plans: list[dict[str, Any]],
    z_src: Tensor,
    z_dst: Tensor,
    templates: Mapping[str, Template],
    tpl_points: Mapping[str, np.ndarray],
    obs_pts: Mapping[str, Tensor],
    lat_np: Mapping[str, np.ndarray],
    cfg: ReconstructConfig,
    embed_loss: float,
) -> list[Reconstruction]:
    """Deform every (observation, candidate) row's template vertices and samples in shared solves, then
    rank each observation's candidates by the Chamfer-L1 of the deformed samples to its points."""
    rows = [(p, sid) for p in plans for sid in p["retrieved"]]
    sets = [np.concatenate((np.asarray(templates[sid].vertices, np.float32), tpl_points[sid])) for _, sid in rows]
    states, sizes = _pad_rows(sets)
    deformed = _deform_rows(model, states, z_src, z_dst, cfg.deform_rows)
    out, row = [], 0
    for p in plans:
        cands = []
        obs = obs_pts[p["id"]]
        for sid in p["retrieved"]:
            n_v = len(templates[sid].vertices)
            verts = deformed[row, :n_v].copy()
            samples = torch.as_tensor(deformed[row, n_v : sizes[row]])
            fit = float(chamfer(samples[None], obs[None].to(samples.dtype), "l1")[0])
            dist = float(np.linalg.norm(lat_np[sid] - p["z"]))
            faces = np.asarray(templates[sid].faces, dtype=np.int64)
            cands.append(Candidate(sid, verts, faces, fit, dist))
            row += 1
        # Stable sort: equal fits keep the latent order (nearest first).
        cands.sort(key=lambda c: c.fit)
        out.append(Reconstruction(p["id"], p["z"], list(p["retrieved"]), cands, False, embed_loss))
    return out
