"""Pose interpolation with a learned flow between key frames of known dense correspondence.

The paper's human animation experiment (docs/MODEL.md, "Training" and "Volume ratio"): key frames X_0 .. X_{T-1}
of one mesh (same connectivity) get fixed 1-D latents z_k evenly spaced in [-1, 1], and a direct-mode flow
(no hub: one solve from z_k to z_{k+1}, dx/dt = h(x, z_k + t dz) s(u) |dz|, s odd so the reverse solve is
the inverse) is fitted to linearly interpolated frames with the vertex-to-vertex L2 loss:

    X_a = (Phi_{k->a}(X_k) + Phi_{k+1->a}(X_{k+1})) / 2,   z_a = (1 - a) z_k + a z_{k+1}
    loss = mean_a mean_v || X_a - ((1 - a) X_k + a X_{k+1}) ||  +  w_edge * mean | |e'| - |e| |

Paper settings: n_f 16 (widths 256, 128, 64, 32, 16), ELU, Adam 2e-3, RK4, 1000 steps, 5 supervised frames;
variants unconstrained, divergence-free (h = curl g), divergence-free + edge loss (weight 2.0).

Because the latent path is linear, the state of the solve from z_k at time a IS Phi_{k->a}(X_k)
(consistency), so one solve per direction and segment yields every frame: all segments, both directions,
in one batched state (2 (T-1), N, 3) on one time grid, with `steps_per_frame` RK4 steps between frames.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor

from .config import SMOOTH_ACTIVATIONS, ConfigError, FlowConfig, load_config
from .deformer import Deformer, resolve_device
from .errors import TrainingError
from .geometry import enclosed_volume
from .losses import mesh_edges

#: progress(step, loss): called after every training step.
ProgressFn = Callable[[int, float], None]

#: The paper's three flow variants (its fourth curve, linear interpolation, needs no training).
POSE_VARIANTS: dict[str, dict[str, Any]] = {
    "unconstrained": {"divergence_free": False, "edge_loss_weight": 0.0},
    "divergence_free": {"divergence_free": True, "edge_loss_weight": 0.0},
    "divergence_free_edge": {"divergence_free": True, "edge_loss_weight": 2.0},
}

#: Volume ratio min..max along the paper's human interpolation (docs/MODEL.md), for tables.
PAPER_VOLUME_RATIO: dict[str, tuple[float, float]] = {
    "linear": (0.776, 1.000),
    "unconstrained": (0.735, 1.008),
    "divergence_free": (0.9963, 1.0003),
    "divergence_free_edge": (0.9986, 1.0032),
}


@dataclass(frozen=True)
class PoseConfig:
    """A pose-interpolation flow and its training (presets: the names in POSE_VARIANTS, paper settings)."""

    # Training steps (paper: 1000) and the Adam learning rate (paper: 2e-3).
    steps: int = 1000
    lr: float = 2e-3
    # IM-NET base width n_f: hidden widths 16 n_f, 8 n_f, 4 n_f, 2 n_f, n_f (paper: 16).
    n_f: int = 16
    # Activation of the flow network (paper: ELU; a divergence-free flow needs a smooth one).
    activation: str = "elu"
    # Volume-conserving flow h = curl g.
    divergence_free: bool = False
    # Weight of the edge-length (isometry) loss (paper: 2.0 for its last variant, else 0).
    edge_loss_weight: float = 0.0
    # Supervised frames per segment, both key frames included (paper: 5).
    train_frames: int = 5
    # RK4 steps between consecutive frames (training and evaluation grids alike).
    steps_per_frame: int = 1
    # Vertices and mesh edges drawn per step (0: all; a subset keeps a CPU step short, the loss unbiased).
    vertices_per_step: int = 0
    edges_per_step: int = 0
    # The flow works on coordinates rescaled so that the key frames' bounding box has this longest side
    # (centred at its middle; outputs are mapped back). The reference code multiplied SMPL (~1.7 tall) by 5;
    # measured on the built-in figure: extent 4.5-9 fits twice as close in 600 steps as extent 0.9, and it
    # makes training independent of the meshes' units.
    frame_extent: float = 8.0
    # Hidden widths of the odd sign network s(u) (the reference code: one layer of 5).
    sign_widths: tuple[int, ...] = (5,)
    # Seed of the network initialisation and of the vertex / edge draws.
    seed: int = 0
    # Wall-clock budget in seconds (stops after the step that crosses it; for benchmarks).
    max_seconds: float | None = None
    # "auto" (CUDA when present), "cpu", "cuda", ...
    device: str = "auto"

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {name: dict(v) for name, v in POSE_VARIANTS.items()}

    def __post_init__(self) -> None:
        object.__setattr__(self, "sign_widths", tuple(int(w) for w in self.sign_widths))
        for name in ("steps", "n_f", "steps_per_frame"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"PoseConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.train_frames < 2:
            raise ConfigError(f"PoseConfig.train_frames must be >= 2 (the key frames), got {self.train_frames}")
        for name in ("vertices_per_step", "edges_per_step", "edge_loss_weight"):
            if getattr(self, name) < 0:
                raise ConfigError(f"PoseConfig.{name} must be >= 0, got {getattr(self, name)}")
        if not (self.lr > 0 and self.frame_extent > 0):
            raise ConfigError(f"PoseConfig.lr and frame_extent must be > 0, got {self.lr}, {self.frame_extent}")
        if self.divergence_free and self.activation.lower() not in SMOOTH_ACTIVATIONS:
            raise ConfigError(
                f"PoseConfig: a divergence-free flow needs one of {list(SMOOTH_ACTIVATIONS)}, got {self.activation!r}"
            )

    @property
    def widths(self) -> tuple[int, ...]:
        return tuple(self.n_f * m for m in (16, 8, 4, 2, 1))

    def flow_config(self) -> FlowConfig:
        """The FlowConfig of the network: 1-D latent, direct pair mode, RK4."""
        return FlowConfig(
            latent_size=1,
            widths=self.widths,
            activation=self.activation,
            divergence_free=self.divergence_free,
            pair_mode="direct",
            sign_widths=self.sign_widths,
            solver="rk4",
            steps=self.steps_per_frame * (self.train_frames - 1),
        )

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PoseConfig:
        return load_config(cls, data, cls.__name__)

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> PoseConfig:
        if name not in cls.PRESETS:
            raise ConfigError(f"PoseConfig: unknown preset {name!r}; valid presets are {sorted(cls.PRESETS)}")
        return cls.from_dict({**cls.PRESETS[name], **overrides})

    def to_dict(self) -> dict[str, Any]:
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out["sign_widths"] = list(self.sign_widths)
        return out

    def replace(self, **changes: Any) -> PoseConfig:
        return dataclasses.replace(self, **changes)


def key_latents(n_frames: int) -> np.ndarray:
    """Fixed 1-D latents of T key frames, evenly spaced in [-1, 1]: (T, 1)."""
    return np.linspace(-1.0, 1.0, int(n_frames), dtype=np.float32)[:, None]


def check_frames(frames: np.ndarray, faces: np.ndarray, name: str = "key frames") -> tuple[np.ndarray, np.ndarray]:
    """(T, V, 3) finite vertices of T >= 2 frames sharing (F, 3) faces with valid indices."""
    v = np.asarray(frames, dtype=np.float32)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 3 or v.shape[0] < 2 or v.shape[2] != 3 or v.shape[1] < 4:
        raise TrainingError(f"{name}: expected vertices (T >= 2, V, 3), got {v.shape}")
    if not np.isfinite(v).all():
        raise TrainingError(f"{name}: vertices contain NaN or infinite values")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0 or f.min() < 0 or f.max() >= v.shape[1]:
        raise TrainingError(f"{name}: faces must be (F, 3) indices into {v.shape[1]} vertices")
    return v, f


def _grid(n_frames: int, steps_per_frame: int, device, dtype) -> tuple[Tensor, Tensor]:
    """Time grid with `steps_per_frame` RK4 steps between frames, and the grid index of each frame."""
    n = (n_frames - 1) * steps_per_frame
    return torch.linspace(0.0, 1.0, n + 1, device=device, dtype=dtype), torch.arange(n_frames) * steps_per_frame


def _segment_rows(frames: Tensor, z: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Rows of all segments: forward from X_k (z_k -> z_k+1), then backward from X_k+1 (z_k+1 -> z_k)."""
    src = torch.cat((frames[:-1], frames[1:]))
    z_src = torch.cat((z[:-1], z[1:]))
    z_dst = torch.cat((z[1:], z[:-1]))
    return src, z_src, z_dst


@dataclass
class PoseResult:
    """A trained pose-interpolation flow."""

    model: Deformer
    config: PoseConfig
    latents: np.ndarray  # (T, 1) fixed key-frame latents
    center: np.ndarray  # (3,) the flow sees (x - center) * scale
    scale: float
    losses: list[float] = field(default_factory=list)  # total loss per step, in the flow's frame
    fit_losses: list[float] = field(default_factory=list)  # vertex-to-vertex term per step, input units
    edge_losses: list[float] = field(default_factory=list)  # edge-length term per step, input units (0: off)
    steps_done: int = 0
    seconds: float = 0.0


def frame_transform(frames: np.ndarray, extent: float) -> tuple[np.ndarray, float]:
    """(center (3,), scale) mapping the key frames' joint bounding box to longest side `extent`."""
    v = np.asarray(frames, dtype=np.float64).reshape(-1, 3)
    lo, hi = v.min(axis=0), v.max(axis=0)
    size = float((hi - lo).max())
    if not size > 0:
        raise TrainingError("key frames: all vertices coincide")
    return (lo + hi) / 2.0, float(extent) / size


def train_pose_flow(
    frames: np.ndarray, faces: np.ndarray, cfg: PoseConfig, progress: ProgressFn | None = None
) -> PoseResult:
    """Fit a flow to the linear interpolation of key frames (T, V, 3) sharing faces (F, 3) (see module doc).

    Raises TrainingError on bad input or a non-finite loss.
    """
    started = time.perf_counter()
    v_np, f_np = check_frames(frames, faces)
    dev = resolve_device(cfg.device)
    gen = torch.Generator().manual_seed(int(cfg.seed))
    model = Deformer(cfg.flow_config(), generator=gen).to(dev)
    z = torch.as_tensor(key_latents(len(v_np)), device=dev)
    center, scale = frame_transform(v_np, cfg.frame_extent)
    x = torch.as_tensor(((v_np - center) * scale).astype(np.float32), device=dev)
    edges = mesh_edges(torch.as_tensor(f_np))
    n_seg, n_v, n_e = len(v_np) - 1, v_np.shape[1], len(edges)
    grid, frame_idx = _grid(cfg.train_frames, cfg.steps_per_frame, dev, x.dtype)
    alpha = torch.linspace(0.0, 1.0, cfg.train_frames, device=dev, dtype=x.dtype)[:, None, None, None]
    src, z_src, z_dst = _segment_rows(x, z)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    result = PoseResult(model, cfg, key_latents(len(v_np)), center, scale)
    use_edges = cfg.edge_loss_weight > 0
    for step in range(1, cfg.steps + 1):
        vid = (
            torch.arange(n_v)
            if not cfg.vertices_per_step or cfg.vertices_per_step >= n_v
            else (torch.randperm(n_v, generator=gen)[: cfg.vertices_per_step])
        )
        vid = vid.to(dev)
        parts = [src[:, vid]]
        if use_edges:
            eid = (
                torch.arange(n_e)
                if not cfg.edges_per_step or cfg.edges_per_step >= n_e
                else (torch.randperm(n_e, generator=gen)[: cfg.edges_per_step])
            )
            e = edges[eid].to(dev)
            parts += [src[:, e[:, 0]], src[:, e[:, 1]]]
        state = torch.cat(parts, dim=1)
        traj = model.trajectory(state, z_src, z_dst, grid)[frame_idx.to(dev)]  # (F, 2S, N, 3)
        k = len(vid)
        forward = traj[:, :n_seg, :k]
        backward = traj.flip(0)[:, n_seg:, :k]  # the backward solve reaches z_a at time 1 - a
        target = (1.0 - alpha) * x[:-1, vid] + alpha * x[1:, vid]  # (F, S, k, 3)
        fit = torch.linalg.vector_norm(0.5 * (forward + backward) - target, dim=-1).mean()
        loss = fit
        edge = torch.zeros((), device=dev)
        if use_edges:
            m = len(eid)
            ea, eb = traj[1:, :, k : k + m], traj[1:, :, k + m :]
            before = torch.linalg.vector_norm(src[:, e[:, 0]] - src[:, e[:, 1]], dim=-1)
            edge = (torch.linalg.vector_norm(ea - eb, dim=-1) - before).abs().mean()
            loss = loss + cfg.edge_loss_weight * edge
        if not bool(torch.isfinite(loss)):
            raise TrainingError(f"pose flow: non-finite loss at step {step}")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        result.losses.append(float(loss.detach()))
        result.fit_losses.append(float(fit.detach()) / scale)
        result.edge_losses.append(float(edge.detach()) / scale)
        result.steps_done = step
        if progress is not None:
            progress(step, result.losses[-1])
        if cfg.max_seconds is not None and time.perf_counter() - started >= cfg.max_seconds:
            break
    model.eval()
    result.seconds = time.perf_counter() - started
    return result


@dataclass
class PoseSequence:
    """Frames along the interpolation. `params`: (n,) global parameter, k + a on segment k (0 .. T-1)."""

    params: np.ndarray
    segment: np.ndarray  # (n,) int, the segment k each frame lies on
    blended: np.ndarray  # (n, V, 3) the paper's frames: (Phi_k->a(X_k) + Phi_k+1->a(X_k+1)) / 2
    forward: np.ndarray  # (n, V, 3) one-sided: X_k deformed to z_a (structurally volume-preserving when div-free)
    backward: np.ndarray  # (n, V, 3) one-sided: X_k+1 deformed to z_a


@torch.no_grad()
def interpolate(
    result: PoseResult,
    frames: np.ndarray,
    frames_per_segment: int = 21,
    steps_per_frame: int = 1,
    chunk: int = 8192,
) -> PoseSequence:
    """In-between frames of a trained flow on every segment of the key frames (T, V, 3), all vertices:
    `frames_per_segment` frames per segment (both ends included; shared ends are listed once), in the
    frames' own units. Vertices go through in chunks of `chunk` (exact: a fixed-step solve treats every
    point on its own)."""
    model, center, scale = result.model, result.center, result.scale
    v = (np.asarray(frames, np.float64) - center) * scale
    x = torch.as_tensor(v.astype(np.float32), device=model.device)
    n_seg = len(x) - 1
    z = torch.as_tensor(key_latents(len(x)), device=x.device)
    src, z_src, z_dst = _segment_rows(x, z)
    grid, idx = _grid(frames_per_segment, steps_per_frame, x.device, x.dtype)
    idx = idx.to(x.device)
    traj = torch.cat(
        [model.trajectory(src[:, lo : lo + chunk], z_src, z_dst, grid)[idx] for lo in range(0, src.shape[1], chunk)],
        dim=2,
    )  # (E, 2S, V, 3)
    fw, bw = traj[:, :n_seg], traj.flip(0)[:, n_seg:]
    blended = 0.5 * (fw + bw)
    a = np.linspace(0.0, 1.0, frames_per_segment)
    params, segment, out_b, out_f, out_k = [], [], [], [], []
    for s in range(n_seg):
        start = 0 if s == 0 else 1
        params.append(s + a[start:])
        segment.append(np.full(len(a) - start, s))
        out_b.append(blended[start:, s])
        out_f.append(fw[start:, s])
        out_k.append(bw[start:, s])

    def cat(parts: list[Tensor]) -> np.ndarray:
        return (torch.cat(parts).cpu().numpy().astype(np.float64) / scale + center).astype(np.float32)

    return PoseSequence(np.concatenate(params), np.concatenate(segment), cat(out_b), cat(out_f), cat(out_k))


def linear_interpolation(frames: np.ndarray, frames_per_segment: int = 21) -> tuple[np.ndarray, np.ndarray]:
    """Vertex-wise linear interpolation of the key frames -> (params (n,), vertices (n, V, 3))."""
    v = np.asarray(frames, dtype=np.float64)
    a = np.linspace(0.0, 1.0, frames_per_segment)[:, None, None]
    params, out = [], []
    for s in range(len(v) - 1):
        start = 0 if s == 0 else 1
        params.append(s + a[start:, 0, 0])
        out.append(((1.0 - a) * v[s] + a * v[s + 1])[start:])
    return np.concatenate(params), np.concatenate(out)


def volume_ratios(vertices: np.ndarray, faces: np.ndarray, reference: float) -> np.ndarray:
    """Enclosed volume of each frame (n, V, 3) over `reference` (the first key frame's volume): (n,)."""
    return np.asarray(enclosed_volume(vertices, faces), dtype=np.float64).reshape(-1) / float(reference)


def edge_distortion(vertices: np.ndarray, rest: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Mean relative edge-length change of each frame (n, V, 3) against `rest` (V, 3): (n,)."""
    e = mesh_edges(torch.as_tensor(np.asarray(faces))).numpy()
    before = np.linalg.norm(rest[e[:, 0]] - rest[e[:, 1]], axis=-1)
    after = np.linalg.norm(vertices[:, e[:, 0]] - vertices[:, e[:, 1]], axis=-1)
    return (np.abs(after - before) / before).mean(axis=-1)


def volume_table(rows: Mapping[str, Mapping[str, float]], digits: int = 4) -> str:
    """Markdown table of min/max volume ratios per method, the paper's beside ours.

    rows: {method: {"min", "max", and optionally "one_sided_min", "one_sided_max", "key_error",
    "edge_distortion", "seconds"}}; method names in PAPER_VOLUME_RATIO get the paper's figures.
    """
    head = (
        "| Method | min ratio | max ratio | paper min | paper max | one-sided min | one-sided max "
        "| key-frame error | edge change | train s |"
    )
    lines = [head, "|---|" + "---:|" * 9]

    def cell(v: Any, d: int = digits) -> str:
        return "-" if v is None else f"{float(v):.{d}f}"

    for name, r in rows.items():
        paper = PAPER_VOLUME_RATIO.get(name)
        cells = [
            name,
            cell(r.get("min")),
            cell(r.get("max")),
            cell(paper[0] if paper else None),
            cell(paper[1] if paper else None),
            cell(r.get("one_sided_min")),
            cell(r.get("one_sided_max")),
            cell(r.get("key_error")),
            cell(r.get("edge_distortion")),
            cell(r.get("seconds"), 0),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def summarise_sequence(
    seq: PoseSequence | None, frames: np.ndarray, faces: np.ndarray, linear: tuple[np.ndarray, np.ndarray] | None = None
) -> dict[str, Any]:
    """Volume ratios and quality figures of a flow's sequence (or of `linear` = (params, vertices)).

    ratio: blended frames' volume over the first key frame's; one-sided: the forward and backward
    deformations (each a single flow map, volume-preserving by construction when divergence-free);
    key_error: mean vertex distance of the blended frames at the key frames to the key frames; edge
    change: mean relative edge-length change against the first key frame, averaged over frames.
    """
    v = np.asarray(frames, dtype=np.float64)
    ref = enclosed_volume(v[0], faces)
    if seq is None:
        params, verts = linear
        ratios = volume_ratios(verts, faces, ref)
        return {
            "params": params.tolist(),
            "ratios": ratios.tolist(),
            "min": float(ratios.min()),
            "max": float(ratios.max()),
            "key_error": 0.0,
            "edge_distortion": float(edge_distortion(verts, v[0], faces).mean()),
        }
    ratios = volume_ratios(seq.blended, faces, ref)
    key_vol = np.asarray(enclosed_volume(v, faces), dtype=np.float64)
    # One-sided maps against their own source: X_k's deformations over vol(X_k), X_k+1's over vol(X_k+1).
    own = np.concatenate(
        [
            volume_ratios(seq.forward, faces, 1.0) / key_vol[seq.segment],
            volume_ratios(seq.backward, faces, 1.0) / key_vol[seq.segment + 1],
        ]
    )
    key = [int(np.argmin(np.abs(seq.params - k))) for k in range(len(v))]
    key_error = float(np.mean([np.linalg.norm(seq.blended[i] - v[k], axis=-1).mean() for k, i in enumerate(key)]))
    return {
        "params": seq.params.tolist(),
        "ratios": ratios.tolist(),
        "min": float(ratios.min()),
        "max": float(ratios.max()),
        "one_sided_forward": (volume_ratios(seq.forward, faces, 1.0) / key_vol[seq.segment]).tolist(),
        "one_sided_min": float(own.min()),
        "one_sided_max": float(own.max()),
        "key_error": key_error,
        "edge_distortion": float(edge_distortion(seq.blended, v[0], faces).mean()),
    }
