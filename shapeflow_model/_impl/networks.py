"""The flow network h(x, z), its divergence-free and mirror-symmetric variants, and the sign network.

Layout of the IM-NET-like MLP (widths w_1..w_L, latent size c):
    a_1 = act(W_1 [x, z] + b_1)
    a_k = act(W_k [a_{k-1}, x, z] + b_k)   (the raw input re-enters every hidden layer; skip_input)
    g   = W_o a_L + b_o                     (3 outputs)

Speed (small nets are bound by per-call overhead on CPU): the latent path of a leg is linear in t,
z(t) = z0 + t dz, so the latent half of every input-fed layer is  Wz z(t) + b = A + t D  with A, D
computed once per shape per solve (`context`). Each evaluation then does one (N, 3) x (3, S) product
for the x parts of all input-fed layers together, and one product per hidden layer.

Divergence-free: h = curl g. The 3x3 Jacobian of g with respect to x is propagated forward through
the layers alongside the activations (forward-mode, three tangents at once), so the curl costs
about 4 forward passes and training differentiates through it with ordinary first-order autograd
(no create_graph double backward).

Mirror symmetry about the plane normal to axis k, R = diag with -1 at k:
    h(x) = (f(x) + R f(Rx)) / 2
(for k = 0: h_x = (f_x(x) - f_x(Rx))/2, h_{y,z} = (f_{y,z}(x) + f_{y,z}(Rx))/2, the paper's formula),
which gives h(Rx) = R h(x) and hence Phi(Rx) = R Phi(x). With f = curl g this equals curl A for the
potential A(x) = (g(x) - R g(Rx)) / 2, a pseudo-vector (A(Rx) = -R A(x): its component along the
normal is even, the in-plane ones odd), because curl[x -> R g(Rx)] = det(R) R (curl g)(Rx) =
-R (curl g)(Rx). So symmetrising the curl as a vector is the same field as the curl of the
pseudo-vector-symmetrised potential: both properties hold at once, and the result stays
divergence-free (x -> R c(Rx) has divergence tr(R Jc R) = tr(Jc) = 0).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor, nn

from .config import ACTIVATIONS, SMOOTH_ACTIVATIONS, ConfigError, FlowConfig


def _elu_grad(x: Tensor) -> Tensor:
    # exp(min(x, 0)) is 1 for x > 0 and exp(x) below; clamping first keeps the unused branch finite.
    return torch.exp(torch.clamp(x, max=0.0))


def _silu_grad(x: Tensor) -> Tensor:
    s = torch.sigmoid(x)
    return s * (1.0 + x * (1.0 - s))


_ACT: dict[str, Callable[[Tensor], Tensor]] = {
    "elu": nn.functional.elu,
    "silu": nn.functional.silu,
    "softplus": nn.functional.softplus,
    "relu": torch.relu,
    "leakyrelu": nn.functional.leaky_relu,
}
_ACT_GRAD: dict[str, Callable[[Tensor], Tensor]] = {
    "elu": _elu_grad,
    "silu": _silu_grad,
    "softplus": torch.sigmoid,
}


def activation(name: str) -> Callable[[Tensor], Tensor]:
    """The activation function called `name` (case-insensitive); unknown names list the valid ones."""
    key = str(name).lower()
    if key not in _ACT:
        raise ConfigError(f"unknown activation {name!r}; valid names are {list(ACTIVATIONS)}")
    return _ACT[key]


def activation_grad(name: str) -> Callable[[Tensor], Tensor]:
    """Derivative of a smooth activation (differentiable itself, for training through a curl)."""
    key = str(name).lower()
    if key not in _ACT_GRAD:
        raise ConfigError(
            f"activation {name!r} has no usable derivative for a divergence-free flow; "
            f"use one of {list(SMOOTH_ACTIVATIONS)}"
        )
    return _ACT_GRAD[key]


def _uniform_(t: Tensor, bound: float, generator: torch.Generator | None) -> None:
    with torch.no_grad():
        t.uniform_(-bound, bound, generator=generator)


class FlowMLP(nn.Module):
    """IM-NET-like MLP g(x, z): R^3 x R^c -> R^3, evaluated from a precomputed latent context."""

    def __init__(
        self,
        latent_size: int,
        widths: tuple[int, ...],
        act: str,
        skip_input: bool = True,
        generator: torch.Generator | None = None,
        input_scale: float = 1.0,
    ):
        super().__init__()
        self.input_scale = float(input_scale)
        self.latent_size = int(latent_size)
        self.widths = tuple(int(w) for w in widths)
        self.act_name = str(act).lower()
        self.act = activation(self.act_name)
        self.skip_input = bool(skip_input)
        n_layers = len(self.widths)
        # Which hidden layers see the raw input (x, z), and where their columns sit in the fused blocks.
        self.input_fed = [k == 0 or self.skip_input for k in range(n_layers)]
        self.offsets: list[int] = []
        total = 0
        for k, w in enumerate(self.widths):
            self.offsets.append(total if self.input_fed[k] else -1)
            total += w if self.input_fed[k] else 0
        self.fused_width = total
        self.w_x = nn.Parameter(torch.empty(3, total))
        self.w_z = nn.Parameter(torch.empty(self.latent_size, total))
        self.b_in = nn.Parameter(torch.empty(total))
        self.w_h = nn.ParameterList(
            [nn.Parameter(torch.empty(self.widths[k - 1], self.widths[k])) for k in range(1, n_layers)]
        )
        # Bias of the hidden layers that do not see the input (their bias is not in b_in).
        self.b_h = nn.ParameterList(
            [nn.Parameter(torch.empty(self.widths[k])) for k in range(1, n_layers) if not self.input_fed[k]]
        )
        self.w_o = nn.Parameter(torch.empty(self.widths[-1], 3))
        self.b_o = nn.Parameter(torch.empty(3))
        self.reset_parameters(generator)

    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        """nn.Linear's default init (U(+-1/sqrt(fan_in))), fan_in counting the whole layer input."""
        n_in = 3 + self.latent_size
        nb = 0
        for k, w in enumerate(self.widths):
            fan_in = (self.widths[k - 1] if k else 0) + (n_in if self.input_fed[k] else 0)
            bound = 1.0 / math.sqrt(fan_in)
            if self.input_fed[k]:
                sl = slice(self.offsets[k], self.offsets[k] + w)
                _uniform_(self.w_x[:, sl], bound, generator)
                _uniform_(self.w_z[:, sl], bound, generator)
                _uniform_(self.b_in[sl], bound, generator)
            if k:
                _uniform_(self.w_h[k - 1], bound, generator)
                if not self.input_fed[k]:
                    _uniform_(self.b_h[nb], bound, generator)
                    nb += 1
        bound = 1.0 / math.sqrt(self.widths[-1])
        _uniform_(self.w_o, bound, generator)
        _uniform_(self.b_o, bound, generator)

    def context_parameters(self) -> list[nn.Parameter]:
        """Parameters that enter only through `context` (the latent part of the input layers)."""
        return [self.w_z, self.b_in]

    def context(self, z0: Tensor, dz: Tensor | None) -> tuple[Tensor, Tensor | None]:
        """Latent contributions A = Wz z0 + b, D = Wz dz of all input-fed layers: (B, S) each.

        At time t of a leg whose latent path is z(t) = z0 + t dz, the layers see A + t D.
        """
        a = torch.addmm(self.b_in, z0, self.w_z)
        d = None if dz is None else dz @ self.w_z
        return a, d

    def _hidden(self, x: Tensor, lat: Tensor, jac: bool):
        """Last hidden activation (B, N, w_L) and, if `jac`, its x-tangents (B, N, 3, w_L)."""
        grad = activation_grad(self.act_name) if jac else None
        if self.input_scale != 1.0:
            x = x * self.input_scale
        h = tang = None
        nb = 0
        for k, w in enumerate(self.widths):
            # Per-layer products, accumulated in place into the fresh product (autograd keeps no copy).
            # Slicing one fused (B, N, S) x-product instead costs a full-size zero-fill per slice in the
            # backward pass; baddbmm opens a parallel region even for tiny batches, which stalls on a
            # busy 2-core machine.
            if self.input_fed[k]:
                sl = slice(self.offsets[k], self.offsets[k] + w)
                wx = self.w_x[:, sl]
                pre = torch.matmul(x, wx).add_(lat[:, None, sl])
                if k:
                    pre = pre.add_(torch.matmul(h, self.w_h[k - 1]))
            else:
                pre = torch.matmul(h, self.w_h[k - 1]).add_(self.b_h[nb])
                nb += 1
            if jac:
                if k == 0:
                    tpre = wx * self.input_scale  # (3, w): d pre / d x, the same at every point
                else:
                    tpre = torch.matmul(tang, self.w_h[k - 1])
                    if self.input_fed[k]:
                        tpre = tpre + wx * self.input_scale
            h = self.act(pre)
            if jac:
                tang = grad(pre).unsqueeze(-2) * tpre
        return h, tang

    def forward(self, x: Tensor, lat: Tensor) -> Tensor:
        """g(x, z): x (B, N, 3), lat = A + t D (B, S) -> (B, N, 3)."""
        h, _ = self._hidden(x, lat, jac=False)
        return torch.matmul(h, self.w_o) + self.b_o

    def jacobian_t(self, x: Tensor, lat: Tensor) -> Tensor:
        """Transposed Jacobian Jt[..., b, a] = d g_a / d x_b: (B, N, 3, 3), differentiable."""
        _, tang = self._hidden(x, lat, jac=True)
        return torch.matmul(tang, self.w_o)

    def curl(self, x: Tensor, lat: Tensor) -> Tensor:
        """curl_x g(x, z): (B, N, 3)."""
        jt = self.jacobian_t(x, lat)
        return torch.stack(
            (
                jt[..., 1, 2] - jt[..., 2, 1],  # d g_z/dy - d g_y/dz
                jt[..., 2, 0] - jt[..., 0, 2],  # d g_x/dz - d g_z/dx
                jt[..., 0, 1] - jt[..., 1, 0],  # d g_y/dx - d g_x/dy
            ),
            dim=-1,
        )


class VelocityField(nn.Module):
    """h(x, z): the flow MLP, optionally as a curl, optionally mirror-symmetric."""

    def __init__(self, cfg: FlowConfig, generator: torch.Generator | None = None):
        super().__init__()
        self.net = FlowMLP(cfg.latent_size, cfg.widths, cfg.activation, cfg.skip_input, generator, cfg.input_scale)
        self.divergence_free = bool(cfg.divergence_free)
        if self.divergence_free:
            activation_grad(cfg.activation)  # refuses ReLU / LeakyReLU with a clear message
        axis = cfg.symmetry_axis
        self.symmetry_axis = axis
        if axis is not None:
            r = torch.ones(3)
            r[axis] = -1.0
            self.register_buffer("mirror", r, persistent=False)
        else:
            self.mirror = None

    def context(self, z0: Tensor, dz: Tensor | None) -> tuple[Tensor, Tensor | None]:
        return self.net.context(z0, dz)

    def _base(self, x: Tensor, lat: Tensor) -> Tensor:
        return self.net.curl(x, lat) if self.divergence_free else self.net(x, lat)

    def forward(self, x: Tensor, lat: Tensor) -> Tensor:
        """h at points x (B, N, 3) for the latent context lat (B, S) -> (B, N, 3)."""
        if self.mirror is None:
            return self._base(x, lat)
        n = x.shape[-2]
        r = self.mirror.to(dtype=x.dtype)
        both = self._base(torch.cat((x, x * r), dim=-2), lat)  # one call on [x; Rx]
        return 0.5 * (both[..., :n, :] + both[..., n:, :] * r)

    def field(self, x: Tensor, z: Tensor) -> Tensor:
        """h(x, z) for plain latents z (B, c) (no leg scaling): for tests and inspection."""
        a, _ = self.context(z, None)
        return self(x, a)


class SignNet(nn.Module):
    """Odd scalar function s(u) of the unit latent direction: bias-free MLP with tanh, s(-u) = -s(u).

    A scalar (not a per-axis vector) keeps s(u) h divergence-free and mirror-symmetric when h is.
    """

    def __init__(self, latent_size: int, widths: tuple[int, ...], generator: torch.Generator | None = None):
        super().__init__()
        dims = (int(latent_size), *(int(w) for w in widths), 1)
        self.layers = nn.ModuleList(nn.Linear(dims[k], dims[k + 1], bias=False) for k in range(len(dims) - 1))
        for layer in self.layers:
            _uniform_(layer.weight, 1.0 / math.sqrt(layer.in_features), generator)

    def forward(self, u: Tensor) -> Tensor:
        """u (B, c) -> s (B, 1)."""
        for k, layer in enumerate(self.layers):
            u = layer(u)
            if k < len(self.layers) - 1:
                u = torch.tanh(u)
        return u
