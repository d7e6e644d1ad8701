"""Configurations of the flow network and of hub-and-spoke training.

Both are frozen dataclasses with a JSON-able `to_dict` and a strict `from_dict` (unknown keys are
refused with the list of valid ones), so that a checkpoint can carry its configuration as plain JSON
and a resumed run can prove it trains the same model.

`load_config(cls, data, where)` is the project's one strict loader of frozen configs (these, PoseConfig,
ReconstructConfig, and every catalog section of the pipeline): it refuses unknown keys (listing the valid
ones), checks every value against the field's type hint (an int is accepted for a float and becomes one,
so that equal configs compare and hash equal; a list becomes a tuple), then lets the class check its own
ranges. Every mistake raises one error, `ConfigError`, that names `where` (e.g. "data_catalog.yaml:
catalog 'demo'.assets") and the key. `config_dict` is its inverse (tuples as lists).

Presets by name: `FlowConfig.preset("light" | "paper")`, `TrainConfig.preset("light" | "paper")`.
`light` is the CPU default (its recipe measured in experiments/results/train_ablation.md);
`paper` holds the paper's ShapeNet sizes and is meant for a GPU.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any, ClassVar, TypeVar

from .errors import ConfigError

#: activation names accepted by the flow network (case-insensitive).
ACTIVATIONS: tuple[str, ...] = ("elu", "silu", "softplus", "relu", "leakyrelu")
#: activations whose second derivative exists: the only ones a curl (divergence-free) flow may use.
SMOOTH_ACTIVATIONS: tuple[str, ...] = ("elu", "silu", "softplus")
ADAPTIVE_SOLVERS: tuple[str, ...] = ("dopri5", "bosh3", "adaptive_heun")
FIXED_SOLVERS: tuple[str, ...] = ("rk4", "midpoint", "euler")
SYMMETRY_PLANES: dict[str, int] = {"yz": 0, "xz": 1, "xy": 2}  # plane -> index of its normal axis
PAIR_MODES: tuple[str, ...] = ("hub", "direct")
CHAMFER_KINDS: tuple[str, ...] = ("squared", "l1")
EMBED_INITS: tuple[str, ...] = ("nearest", "random")
LR_SCHEDULES: tuple[str, ...] = ("constant", "cosine")


C = TypeVar("C")

_KIND_WORDS = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}


def _coerce(value: Any, hint: Any, name: str) -> Any:
    """`value` checked against type hint `hint` (coerced where lossless); ConfigError naming `name`."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is Any or isinstance(hint, typing.TypeVar):
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        options = [a for a in args if a is not type(None)]
        for option in options:
            try:
                return _coerce(value, option, name)
            except ConfigError:
                continue
        words = " or ".join(_KIND_WORDS.get(a, getattr(a, "__name__", str(a))) for a in options)
        raise ConfigError(f"{name} must be {words}{' or null' if type(None) in args else ''}, got {value!r}")
    if hint in _KIND_WORDS:
        ok = isinstance(value, hint) and (hint is bool or not isinstance(value, bool))
        if hint is float and isinstance(value, int) and not isinstance(value, bool):
            return float(value)
        if not ok:
            raise ConfigError(f"{name} must be {_KIND_WORDS[hint]}, got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{name} must be a list, got {value!r}")
        item = args[0] if args else Any
        return tuple(_coerce(v, item, f"{name}[{k}]") for k, v in enumerate(value))
    if origin is dict or hint is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{name} must be a mapping, got {value!r}")
        return dict(value)
    return value


def load_config(cls: type[C], data: Mapping[str, Any] | None, where: str | None = None) -> C:
    """An instance of the frozen dataclass `cls` from `data` (None: the defaults). See the module doc."""
    where = where or cls.__name__
    data = {} if data is None else data
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a mapping, got {type(data).__name__}")
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    unknown = sorted(set(map(str, data)) - set(names))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; valid keys are {names}")
    hints = typing.get_type_hints(cls)
    try:
        kwargs = {key: _coerce(value, hints.get(key, Any), key) for key, value in data.items()}
        return cls(**kwargs)
    except ConfigError as exc:
        message = str(exc)
        raise ConfigError(message if message.startswith(where) else f"{where}: {message}") from None
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from exc


def config_dict(config: Any) -> dict[str, Any]:
    """The JSON form of a config dataclass (tuples as lists): what `load_config` reads back."""
    return {
        f.name: list(v) if isinstance(v := getattr(config, f.name), tuple) else v
        for f in dataclasses.fields(config)
        if f.init
    }


def _from_dict(cls: type, data: dict[str, Any]) -> Any:
    return load_config(cls, data, cls.__name__)


def _to_dict(obj: Any) -> dict[str, Any]:
    out = {}
    for f in fields(obj):
        v = getattr(obj, f.name)
        out[f.name] = list(v) if isinstance(v, tuple) else v
    return out


def _preset(cls: type, presets: dict[str, dict[str, Any]], name: str, overrides: dict[str, Any]) -> Any:
    if name not in presets:
        raise ConfigError(f"{cls.__name__}: unknown preset {name!r}; valid presets are {sorted(presets)}")
    return _from_dict(cls, {**presets[name], **overrides})


@dataclass(frozen=True)
class FlowConfig:
    """The deformation network h(x, z) and how its ODE is integrated."""

    # Size c of each shape's latent code (paper: 128 for reconstruction, 512 for canonicalisation).
    latent_size: int = 32
    # Hidden layer widths of the IM-NET-like MLP (paper n_f = 128: 2048, 1024, 512, 256, 128).
    widths: tuple[int, ...] = (64, 64, 64)
    # Activation by name: elu, silu, softplus, relu, leakyrelu (divergence-free needs a smooth one).
    activation: str = "elu"
    # Concatenate the raw input (x, z) again into every hidden layer, as IM-NET does.
    skip_input: bool = True
    # The network sees s * x: on the unit cube |x| <= 0.5, so at a standard initialisation the field is
    # nearly constant in space (a translation) until the x weights grow; a larger scale lets it bend space
    # from the first steps (the pose experiment's frame of extent 8 does the same for figures).
    input_scale: float = 1.0
    # Volume-conserving flow h = curl g (4-5x the cost of the plain flow).
    divergence_free: bool = False
    # Mirror symmetry of the field about a coordinate plane through the origin ("yz", "xz", "xy") or None.
    symmetry_plane: str | None = None
    # "hub": legs to and from the zero hub latent (sign +1 / -1, no sign network);
    # "direct": one solve from z_i to z_j with an odd sign network s(u).
    pair_mode: str = "hub"
    # Hidden widths of the bias-free tanh sign network (direct mode only).
    sign_widths: tuple[int, ...] = (32,)
    # ODE solver: dopri5, bosh3, adaptive_heun (adaptive) or rk4, midpoint, euler (fixed step).
    solver: str = "rk4"
    # Relative / absolute tolerance of adaptive solvers.
    rtol: float = 1e-4
    atol: float = 1e-4
    # Steps per leg (t in [0, 1]) of fixed-step solvers.
    steps: int = 4
    # Steps per leg of fixed-step solvers where no gradient is taken (canonical coordinates, correspondence,
    # assets, validation scores); None: `steps`. Round trips to the hub and back close far better with more
    # steps (the light preset's rk4 x 4: max error 4e-3 on the demo chairs; x 16: 1.3e-5) at no cost in fit.
    inference_steps: int | None = None
    # Gradients by the adjoint ODE instead of backpropagation through the solver (less memory, slower).
    adjoint: bool = False

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        # docs/MODEL.md calibration: [x, z] -> 3 x 64 ELU -> 3, latent 32, rk4 with 4 steps per leg. Without the
        # input re-concatenation: 13% cheaper per step and no worse on held-out chairs (measured, 300 steps).
        # The x input scaled by 4 (the unit cube's |x| <= 0.5 would leave the field nearly constant in space
        # at first): held-out ratio 0.196 instead of 0.235 on the demo chairs at 1,500 steps.
        # Inference at rk4 x 16: the held-out ratio is the same (0.1961 at x 4, 0.1965 at x 16) and the round trip
        # to the hub and back 300x tighter.
        "light": {"skip_input": False, "input_scale": 4.0, "inference_steps": 16},
        # Paper, ShapeNet: n_f = 128, ReLU, dopri5 at 1e-4, symmetry about the yz plane.
        "paper": {
            "latent_size": 128,
            "widths": (2048, 1024, 512, 256, 128),
            "skip_input": True,
            "activation": "relu",
            "symmetry_plane": "yz",
            "solver": "dopri5",
            "rtol": 1e-4,
            "atol": 1e-4,
        },
    }

    def __post_init__(self) -> None:
        object.__setattr__(self, "widths", tuple(int(w) for w in self.widths))
        object.__setattr__(self, "sign_widths", tuple(int(w) for w in self.sign_widths))
        object.__setattr__(self, "activation", str(self.activation).lower())
        if self.latent_size < 1:
            raise ConfigError(f"FlowConfig.latent_size must be >= 1, got {self.latent_size}")
        if not self.widths or min(self.widths) < 1:
            raise ConfigError(f"FlowConfig.widths must be a non-empty tuple of positive ints, got {self.widths}")
        if self.activation not in ACTIVATIONS:
            raise ConfigError(
                f"FlowConfig.activation: unknown activation {self.activation!r}; valid names are {list(ACTIVATIONS)}"
            )
        if self.divergence_free and self.activation not in SMOOTH_ACTIVATIONS:
            raise ConfigError(
                f"FlowConfig: a divergence-free flow needs a C^2 activation "
                f"(one of {list(SMOOTH_ACTIVATIONS)}); {self.activation!r} is piecewise linear, "
                f"so the curl of its potential is zero almost everywhere"
            )
        if self.symmetry_plane is not None and self.symmetry_plane not in SYMMETRY_PLANES:
            raise ConfigError(
                f"FlowConfig.symmetry_plane: unknown plane {self.symmetry_plane!r}; "
                f"valid values are {sorted(SYMMETRY_PLANES)} or None"
            )
        if self.pair_mode not in PAIR_MODES:
            raise ConfigError(f"FlowConfig.pair_mode: unknown mode {self.pair_mode!r}; valid are {list(PAIR_MODES)}")
        if self.solver not in ADAPTIVE_SOLVERS + FIXED_SOLVERS:
            raise ConfigError(
                f"FlowConfig.solver: unknown solver {self.solver!r}; valid are {list(ADAPTIVE_SOLVERS + FIXED_SOLVERS)}"
            )
        if self.steps < 1:
            raise ConfigError(f"FlowConfig.steps must be >= 1, got {self.steps}")
        if self.inference_steps is not None and self.inference_steps < 1:
            raise ConfigError(f"FlowConfig.inference_steps must be >= 1 (or None: steps), got {self.inference_steps}")
        if not self.input_scale > 0:
            raise ConfigError(f"FlowConfig.input_scale must be > 0, got {self.input_scale}")
        if not (self.rtol > 0 and self.atol > 0):
            raise ConfigError(f"FlowConfig.rtol and atol must be > 0, got {self.rtol}, {self.atol}")

    @property
    def adaptive(self) -> bool:
        return self.solver in ADAPTIVE_SOLVERS

    @property
    def symmetry_axis(self) -> int | None:
        """Index of the axis the mirror plane is normal to (yz -> 0), or None."""
        return None if self.symmetry_plane is None else SYMMETRY_PLANES[self.symmetry_plane]

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> FlowConfig:
        return _from_dict(cls, data)

    def to_dict(self) -> dict[str, Any]:
        return _to_dict(self)

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> FlowConfig:
        return _preset(cls, cls.PRESETS, name, overrides)

    def replace(self, **changes: Any) -> FlowConfig:
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True)
class EmbedConfig:
    """How new shapes are embedded into a trained space (`embed_shapes`: only their latents move, the network
    frozen). Training's held-out validation and reconstruction each make theirs (`TrainConfig.embedding`,
    `ReconstructConfig.embedding`); the pipeline's embedding of new catalog shapes uses it directly."""

    iterations: int = 30  # Adam updates of the new latents
    lr: float = 1e-2  # their learning rate
    init_std: float = 1e-4  # the std of their N(0, std^2) start
    refs: int = 4  # reference (training) shapes each new shape is compared with per iteration
    ref_pool: int = 32  # at most this many references, drawn once
    points_per_shape: int = 512  # points sampled per shape and iteration
    chamfer: str = "squared"  # the Chamfer of the objective: "squared" or "l1"
    seed: int = 0  # seed of the pool, the start and every sample
    init: str = "random"  # "random" (the paper) or "nearest": start at the nearest reference's latent

    def __post_init__(self) -> None:
        for name in ("refs", "ref_pool", "points_per_shape"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"EmbedConfig.{name} must be >= 1, got {getattr(self, name)}")
        if int(self.iterations) < 0:
            raise ConfigError(f"EmbedConfig.iterations must be >= 0, got {self.iterations}")
        if not (float(self.lr) > 0 and float(self.init_std) > 0):
            raise ConfigError(f"EmbedConfig.lr and init_std must be > 0, got {self.lr}, {self.init_std}")
        if self.chamfer not in CHAMFER_KINDS:
            raise ConfigError(f"EmbedConfig.chamfer: unknown kind {self.chamfer!r}; valid are {list(CHAMFER_KINDS)}")
        if self.init not in EMBED_INITS:
            raise ConfigError(f"EmbedConfig.init: unknown init {self.init!r}; valid are {list(EMBED_INITS)}")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EmbedConfig:
        return _from_dict(cls, data)

    def to_dict(self) -> dict[str, Any]:
        return _to_dict(self)


def check_world_size(batch_pairs: int, world_size: int) -> None:
    """Data-parallel training splits each global batch of `batch_pairs` pairs evenly between `world_size`
    ranks (shapeflow_model.distributed): ConfigError unless it divides."""
    if world_size < 1:
        raise ConfigError(f"world_size must be >= 1, got {world_size}")
    if batch_pairs % world_size:
        raise ConfigError(
            f"TrainConfig.batch_pairs {batch_pairs} is not a multiple of world_size {world_size}: every rank "
            f"takes the same share of the global batch (next multiple: {world_size * (batch_pairs // world_size + 1)})"
        )


@dataclass(frozen=True)
class TrainConfig:
    """Hub-and-spoke training of the flow network and the per-shape latent codes (auto-decoder)."""

    # Total optimisation steps (a resumed run may raise it to train further).
    steps: int = 2000
    # Random shape pairs (i, j) per step; each pair is deformed both ways.
    batch_pairs: int = 8
    # Surface points sampled per shape and step (with replacement, a fresh subset every step).
    points_per_shape: int = 512
    # Adam learning rates of the network and of the latent table.
    lr_net: float = 1e-3
    lr_latents: float = 1e-2
    # Standard deviation of the N(0, std^2) initial latent codes (paper: 0.1).
    latent_init_std: float = 0.1
    # Learning-rate schedule of both groups, a pure function of the step (nothing to checkpoint):
    # "constant", or "cosine" (half a cosine from the base rates down to lr_final_factor x them at `steps`).
    # Either starts with a linear warm-up over `warmup_steps`. With "cosine" the horizon is `steps`, so
    # resuming with a raised `steps` continues on the longer schedule (a jump up from where it had decayed).
    lr_schedule: str = "constant"
    warmup_steps: int = 0
    lr_final_factor: float = 0.0
    # Latent prior (auto-decoder, as DeepSDF): adds latent_reg x mean ||z||^2 over the batch's rows to the
    # loss (a Gaussian prior on the codes: keeps the latent table compact so that held-out shapes, fitted
    # with few steps from a nearby code, land among the training codes).
    latent_reg: float = 0.0
    # Hub prior: adds this x the mean squared distance a training point travels to the hub (Phi_i0(x) - x).
    # Without it the hub is wherever the legs meet, possibly far from every shape; with it the hub is the
    # collection's closest common shape, the frame canonical outputs are read in.
    hub_displacement_weight: float = 0.0
    # Write last.pt every this many steps (and at the end).
    checkpoint_every: int = 100
    # Validate on the held-out shapes every this many steps (0: only at the end).
    val_every: int = 200
    # Fraction of the shapes held out for validation (at least one when > 0 and there are >= 3 shapes).
    val_fraction: float = 0.2
    # Held-out pairs the validation Chamfer is averaged over (each deformed both ways).
    val_pairs: int = 16
    # Adam steps that fit the held-out latents with the network frozen, before each validation.
    val_fit_steps: int = 30
    # Training shapes each held-out shape is compared with per fitting step.
    val_refs: int = 2
    # Points per shape when scoring held-out pairs (capped by the smallest shape). Many, because the Chamfer
    # between two samples of one surface has a floor ~ area / (pi N): at 256 points it is a fifth of a
    # typical chair-to-chair identity Chamfer, which would hide the flow's progress.
    val_points: int = 2048
    # Points per shape and fitting step when fitting held-out latents (cheap, noisy is fine).
    val_fit_points: int = 256
    # Seed of the network initialisation, the latent table, the split and all sampling.
    seed: int = 0
    # Mirror each sampled point subset about the flow's symmetry plane (half sampled, half mirrored).
    symmetric_duplication: bool = False
    # Weight of the edge-length (isometry) loss; needs meshes passed to training.
    edge_loss_weight: float = 0.0
    # Mesh edges sampled per shape and step for the edge-length loss.
    edges_per_shape: int = 256
    # Chamfer used for the loss and the validation: "squared" (mean squared NN distance) or "l1" (unsquared).
    chamfer: str = "squared"
    # Learning rate and initial std of latent fitting (held-out validation and embedding; paper: 1e-2, 1e-4).
    embed_lr: float = 1e-2
    embed_init_std: float = 1e-4
    # How held-out latents start before fitting: "nearest" (latent of the training shape nearest by plain
    # Chamfer: converges in a few dozen steps) or "random" (the paper's N(0, embed_init_std^2)).
    embed_init: str = "nearest"
    # Wall-clock budget in seconds (stops after the step that crosses it; timing-dependent, for benchmarks).
    max_seconds: float | None = None
    # "auto" (CUDA when present, else CPU), "cpu", "cuda", "cuda:1", ...
    device: str = "auto"

    # Fields a resumed run may change without changing what is trained.
    RUNTIME_FIELDS: ClassVar[frozenset[str]] = frozenset(
        {"steps", "checkpoint_every", "val_every", "max_seconds", "device"}
    )

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        # Measured on 2 cores (experiments/results/train_ablation.md): 8 pairs x 512 points; the network at 1e-2 and
        # the latents below it at 3e-3, 100 warm-up steps then a cosine to 0 over `steps`; the hub prior.
        # At docs/MODEL.md's calibration rates (1e-3 / 1e-2, constant, no prior) the held-out ratio after 1,500
        # steps was 0.34 on the demo chairs and canonical-space label transfer no better than the original's.
        "light": {
            "lr_net": 1e-2,
            "lr_latents": 3e-3,
            "lr_schedule": "cosine",
            "warmup_steps": 100,
            "hub_displacement_weight": 0.05,
            "val_every": 500,
        },
        # Paper, ShapeNet: 256 pairs (8 GPUs), 204,800 steps, one learning rate, symmetric data.
        "paper": {
            "steps": 204800,
            "batch_pairs": 256,
            "points_per_shape": 512,
            "lr_net": 1e-3,
            "lr_latents": 1e-3,
            "checkpoint_every": 1000,
            "val_every": 2000,
        },
    }

    def __post_init__(self) -> None:
        positive = (
            "steps",
            "batch_pairs",
            "points_per_shape",
            "checkpoint_every",
            "val_pairs",
            "val_points",
            "val_fit_points",
            "edges_per_shape",
        )
        for name in positive:
            if getattr(self, name) < 1:
                raise ConfigError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        non_negative = (
            "val_every",
            "val_fit_steps",
            "edge_loss_weight",
            "warmup_steps",
            "latent_reg",
            "hub_displacement_weight",
        )
        for name in non_negative:
            if getattr(self, name) < 0:
                raise ConfigError(f"TrainConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.val_refs < 1:
            raise ConfigError(f"TrainConfig.val_refs must be >= 1, got {self.val_refs}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ConfigError(f"TrainConfig.val_fraction must be in [0, 1), got {self.val_fraction}")
        for name in ("lr_net", "lr_latents", "latent_init_std", "embed_lr", "embed_init_std"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"TrainConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ConfigError(
                f"TrainConfig.lr_schedule: unknown schedule {self.lr_schedule!r}; valid are {list(LR_SCHEDULES)}"
            )
        if not 0.0 <= self.lr_final_factor <= 1.0:
            raise ConfigError(f"TrainConfig.lr_final_factor must be in [0, 1], got {self.lr_final_factor}")
        if self.chamfer not in CHAMFER_KINDS:
            raise ConfigError(f"TrainConfig.chamfer: unknown kind {self.chamfer!r}; valid are {list(CHAMFER_KINDS)}")
        if self.embed_init not in EMBED_INITS:
            raise ConfigError(
                f"TrainConfig.embed_init: unknown init {self.embed_init!r}; valid are {list(EMBED_INITS)}"
            )
        if self.symmetric_duplication and self.points_per_shape < 2:
            raise ConfigError("TrainConfig.symmetric_duplication needs points_per_shape >= 2")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        return _from_dict(cls, data)

    def to_dict(self) -> dict[str, Any]:
        return _to_dict(self)

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> TrainConfig:
        return _preset(cls, cls.PRESETS, name, overrides)

    def replace(self, **changes: Any) -> TrainConfig:
        return dataclasses.replace(self, **changes)

    def embedding(self, seed: int) -> EmbedConfig:
        """The embedding of the held-out validation shapes (every `val_every` steps)."""
        return EmbedConfig(
            iterations=self.val_fit_steps,
            lr=self.embed_lr,
            init_std=self.embed_init_std,
            refs=self.val_refs,
            points_per_shape=self.val_fit_points,
            chamfer=self.chamfer,
            seed=seed,
            init=self.embed_init,
        )

    def lr_factor(self, step: int) -> float:
        """Multiplier of the base learning rates for the update that makes step `step` + 1 (step from 0)."""
        factor = 1.0
        if self.warmup_steps and step < self.warmup_steps:
            factor = (step + 1) / self.warmup_steps
        if self.lr_schedule == "cosine":
            span = max(1, self.steps - self.warmup_steps)
            progress = min(1.0, max(0.0, (step - self.warmup_steps) / span))
            factor *= self.lr_final_factor + (1.0 - self.lr_final_factor) * 0.5 * (1.0 + math.cos(math.pi * progress))
        return factor

    def identity_dict(self) -> dict[str, Any]:
        """The fields that define what is trained (a resume must match them exactly)."""
        return {k: v for k, v in self.to_dict().items() if k not in self.RUNTIME_FIELDS}
