"""The fused CPU engine for fixed-grid RK4 legs (`_fused/fused_flow.c`), and when the deformer uses it.

The light flow network is too small for a framework: eager PyTorch runs each layer of each of the 32
evaluations of a training step as a separate kernel over a (B N, 64) tensor that does not fit in the cache,
so most of a step is memory traffic and per-call overhead. The C engine integrates tiles of 16 points
through a whole leg with their activations in registers, and computes the backward pass of the solve by
hand (recomputing each tile's forward solve into a tile-local tape), the same gradients autograd would
give through the solver. Tiles are split between `torch.get_num_threads()` threads (the ctypes calls
release the GIL).

It is compiled on first use with the system C compiler (`$CC`, else `cc`) into a cache folder
(`$SHAPEFLOW_CACHE_DIR`, else `$XDG_CACHE_HOME/shapeflow` or `~/.cache/shapeflow`), keyed by the source, the
flags and the compiler, and loaded with ctypes. Without a compiler, or with `SHAPEFLOW_FUSED=0`, every leg
runs on the torch path (torchdiffeq), with the same results up to float rounding.

Used when: CPU, float32, solver "rk4" (torchdiffeq's 3/8 rule, the same arithmetic), no adjoint while
gradients are recorded, a field that is not divergence-free (mirror symmetry is supported), ELU / ReLU /
LeakyReLU, hidden widths multiples of 16, at most 8 layers.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import warnings
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

SOURCE = Path(__file__).with_name("_fused") / "fused_flow.c"
TILE = 16  # points per tile (TILE in the C source)
MAX_LAYERS = 8
ACTIVATIONS = {"elu": 0, "relu": 1, "leakyrelu": 2}
_FLAGS = ("-O3", "-std=gnu11", "-fPIC", "-shared")

_lock = threading.Lock()
_lib: ctypes.CDLL | None = None
_lib_error: str | None = None
_enabled = os.environ.get("SHAPEFLOW_FUSED", "1").strip().lower() not in ("0", "false", "no", "off")
_pool: ThreadPoolExecutor | None = None
_pool_key: tuple[int, int] = (0, 0)  # (process id, threads): a forked child builds its own pool


def cache_dir() -> Path:
    if os.environ.get("SHAPEFLOW_CACHE_DIR"):
        return Path(os.environ["SHAPEFLOW_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "shapeflow"


def _compiler() -> str | None:
    cc = os.environ.get("CC", "cc")
    return shutil.which(cc) or shutil.which("gcc") or shutil.which("clang")


def _cpu_signature() -> str:
    """What -march=native compiles for: the CPU model and feature flags (a cache shared by machines with
    different CPUs must not hand one of them code it cannot run)."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return platform.processor()
    keep = [ln for ln in lines if ln.split(":")[0].strip() in ("model name", "flags", "Features", "CPU part")]
    return "\n".join(sorted(set(keep)))


def _build(cc: str, rebuild: bool = False) -> Path:
    """Compile the engine into the cache (atomic rename, so concurrent processes never load half a file)."""
    version = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30).stdout
    arch = ["-march=native"] if platform.machine() in ("x86_64", "AMD64", "i686") else ["-mcpu=native"]
    src = SOURCE.read_bytes()
    ident = repr((_FLAGS, arch, version, platform.machine(), _cpu_signature()))
    key = hashlib.sha256(src + ident.encode()).hexdigest()[:16]
    out = cache_dir() / f"fused_flow-{key}.so"
    if out.is_file() and not rebuild:
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".build-", suffix=".so", dir=out.parent)
    os.close(fd)
    try:
        for flags in (arch, []):  # -march=native where the compiler knows it, else the default target
            proc = subprocess.run(
                [cc, *_FLAGS, *flags, "-o", tmp, str(SOURCE)], capture_output=True, text=True, timeout=300
            )
            if proc.returncode == 0:
                os.replace(tmp, out)
                return out
        raise RuntimeError(f"{cc} failed on {SOURCE.name}: {proc.stderr.strip()[-500:]}")
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def library() -> ctypes.CDLL | None:
    """The loaded engine, building it on first use; None (with one warning) when it cannot be built."""
    global _lib, _lib_error
    if _lib is not None or _lib_error is not None:
        return _lib
    with _lock:
        if _lib is None and _lib_error is None:
            try:
                cc = _compiler()
                if cc is None:
                    raise RuntimeError("no C compiler found (set $CC)")
                try:
                    lib = ctypes.CDLL(str(_build(cc)))
                except OSError:  # a damaged file in the cache: build it again, once
                    lib = ctypes.CDLL(str(_build(cc, rebuild=True)))
                p, i = ctypes.c_void_p, ctypes.c_int
                lib.leg_forward.argtypes = [p, p, i, i, p, p, p, p, p, p, i, i, i]
                lib.leg_backward.argtypes = [p, p, i, i, p, p, p, p, p, p, p, i, p, p, p, p, i, i]
                lib.nearest_both.argtypes = [i, i, i, p, p, p, p, i, i]
                lib.leg_forward.restype = lib.leg_backward.restype = lib.nearest_both.restype = i
                _lib = lib
            except (OSError, RuntimeError, subprocess.SubprocessError) as exc:
                _lib_error = str(exc)
                warnings.warn(f"fused CPU engine unavailable, using the torch path: {exc}", stacklevel=3)
    return _lib


def set_enabled(flag: bool) -> bool:
    """Switch the fused engine on or off for this process; returns the previous setting."""
    global _enabled
    old, _enabled = _enabled, bool(flag)
    return old


@contextmanager
def disabled():
    """Run the block on the torch path (for comparisons and tests)."""
    old = set_enabled(False)
    try:
        yield
    finally:
        set_enabled(old)


def supports(cfg, points: Tensor, grad: bool) -> bool:
    """Whether a leg of a model with FlowConfig `cfg` on `points` runs on the fused engine."""
    return (
        _enabled
        and points.device.type == "cpu"
        and points.dtype == torch.float32
        and cfg.solver == "rk4"
        and not (cfg.adjoint and grad)
        and not cfg.divergence_free
        and cfg.activation in ACTIVATIONS
        and len(cfg.widths) <= MAX_LAYERS
        and all(w % 16 == 0 for w in cfg.widths)
        and library() is not None
    )


def _threads(tiles: int) -> list[tuple[int, int]]:
    n = max(1, min(torch.get_num_threads(), tiles // 4 or 1))
    bounds = [tiles * k // n for k in range(n + 1)]
    return [(bounds[k], bounds[k + 1]) for k in range(n)]


def _run(calls) -> None:
    """Run the ctypes calls (one per thread range) in parallel; raise on a non-zero return code."""
    global _pool, _pool_key
    if len(calls) == 1:
        codes = [calls[0]()]
    else:
        with _lock:
            key = (os.getpid(), len(calls))
            if _pool is None or _pool_key[0] != key[0] or _pool_key[1] < key[1]:
                if _pool is not None and _pool_key[0] == key[0]:
                    _pool.shutdown(wait=False)
                _pool = ThreadPoolExecutor(len(calls), thread_name_prefix="shapeflow-fused")
                _pool_key = key
            pool = _pool
        codes = list(pool.map(lambda f: f(), calls))
    bad = [c for c in codes if c != 0]
    if bad:
        raise RuntimeError(f"fused engine returned error code {bad[0]}")


def _ptr(t: Tensor) -> int:
    return t.data_ptr()


class MLPLayout:
    """The FlowMLP's parameters in the engine's layout (see the C source's header)."""

    def __init__(self, net, mirror_axis: int | None = None):
        self.net = net
        widths = net.widths
        fed = [net.offsets[k] if net.input_fed[k] else -1 for k in range(len(widths))]
        mirror = -1 if mirror_axis is None else int(mirror_axis)
        self.meta = torch.tensor(
            [len(widths), net.fused_width, ACTIVATIONS[net.act_name], *widths, *fed, mirror], dtype=torch.int32
        )

    def params(self) -> list[Tensor]:
        """The tensors the engine reads (all but the latent half of the input layers, w_z and b_in)."""
        n = self.net
        return [n.w_x, *n.w_h, *n.b_h, n.w_o, n.b_o]

    def pack(self) -> Tensor:
        n = self.net
        parts = [(n.w_x.detach() * n.input_scale).reshape(-1)]  # the engine sees x; the network s x
        nb = 0
        for k in range(1, len(n.widths)):
            w = n.w_h[k - 1].detach()
            parts += [w.reshape(-1), w.t().reshape(-1)]
            if n.input_fed[k]:
                parts.append(w.new_zeros(n.widths[k]))
            else:
                parts.append(n.b_h[nb].detach())
                nb += 1
        parts += [n.w_o.detach().t().reshape(-1), n.b_o.detach()]
        return torch.cat(parts).contiguous()

    def grad_size(self) -> int:
        n = self.net
        size = 3 * n.fused_width + 3 * n.widths[-1] + 3
        for k in range(1, len(n.widths)):
            size += n.widths[k - 1] * n.widths[k] + n.widths[k]
        return size

    def unpack_grads(self, flat: Tensor) -> list[Tensor]:
        """Flat engine gradients -> one tensor per `params()` entry, in that order."""
        n = self.net
        pos = 0

        def take(count: int) -> Tensor:
            nonlocal pos
            out = flat[pos : pos + count]
            pos += count
            return out

        g_wx = take(3 * n.fused_width).reshape(3, n.fused_width) * n.input_scale
        g_wh, g_bh = [], []
        for k in range(1, len(n.widths)):
            g_wh.append(take(n.widths[k - 1] * n.widths[k]).reshape(n.widths[k - 1], n.widths[k]))
            gb = take(n.widths[k])
            if not n.input_fed[k]:
                g_bh.append(gb)
        g_wo = take(3 * n.widths[-1]).reshape(3, n.widths[-1]).t()
        g_bo = take(3)
        return [g_wx, *g_wh, *g_bh, g_wo.contiguous(), g_bo]


class _Leg(torch.autograd.Function):
    @staticmethod
    def forward(ctx, layout: MLPLayout, x: Tensor, a: Tensor, d: Tensor, scale: Tensor, grid: Tensor, *params):
        lib = library()
        x, a, d, scale = (t.detach().contiguous() for t in (x, a, d, scale))
        packed = layout.pack()
        b, n = x.shape[0], x.shape[1]
        out = torch.empty_like(x)
        tiles = b * -(-n // TILE)
        steps = len(grid) - 1
        calls = [
            (lambda lo=lo, hi=hi: lib.leg_forward(
                _ptr(layout.meta), _ptr(packed), b, n, _ptr(x), _ptr(out), _ptr(a), _ptr(d), _ptr(scale),
                _ptr(grid), steps, lo, hi))
            for lo, hi in _threads(tiles)
        ]  # fmt: skip
        _run(calls)
        ctx.layout = layout
        ctx.save_for_backward(x, a, d, scale, grid, packed)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, g_out: Tensor):
        lib = library()
        x, a, d, scale, grid, packed = ctx.saved_tensors
        layout: MLPLayout = ctx.layout
        g_out = g_out.contiguous()
        b, n = x.shape[0], x.shape[1]
        tiles = b * -(-n // TILE)
        ranges = _threads(tiles)
        g_x = torch.empty_like(x)
        k = len(ranges)
        grads = torch.zeros(k, layout.grad_size())
        g_a = torch.zeros(k, *a.shape)
        g_d = torch.zeros(k, *d.shape)
        g_s = torch.zeros(k, b)
        calls = [
            (lambda r=r, lo=lo, hi=hi: lib.leg_backward(
                _ptr(layout.meta), _ptr(packed), b, n, _ptr(x), _ptr(g_out), _ptr(g_x), _ptr(a), _ptr(d),
                _ptr(scale), _ptr(grid), len(grid) - 1, _ptr(grads[r]), _ptr(g_a[r]), _ptr(g_d[r]),
                _ptr(g_s[r]), lo, hi))
            for r, (lo, hi) in enumerate(ranges)
        ]  # fmt: skip
        _run(calls)
        g_params = layout.unpack_grads(grads.sum(0))
        return (None, g_x, g_a.sum(0), g_d.sum(0), g_s.sum(0), None, *g_params)


def solve_leg(
    net, points: Tensor, a: Tensor, d: Tensor, scale: Tensor, grid: Tensor, mirror_axis: int | None = None
) -> Tensor:
    """x(t1) of dx/dt = h(x, A + t D) * scale on the fixed grid (RK4, 3/8 rule), on the fused engine.

    net: the FlowMLP g; points (B, N, 3); a, d: latent contexts (B, S); scale (B,); grid (steps + 1,);
    mirror_axis: h = g, or with an axis h(x) = (g(x) + R g(Rx)) / 2 (R reflects that axis)."""
    layout = MLPLayout(net, mirror_axis)
    return _Leg.apply(layout, points, a, d, scale, grid.contiguous(), *layout.params())


def nearest_supported(a: Tensor, b: Tensor) -> bool:
    return _enabled and a.device.type == "cpu" and a.dtype == b.dtype == torch.float32 and library() is not None


def nearest_both(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """Nearest-neighbour indices both ways: a (B, N, 3), b (B, M, 3) -> (B, N) into b, (B, M) into a."""
    lib = library()
    a, b = a.detach().contiguous(), b.detach().contiguous()
    rows, n, m = a.shape[0], a.shape[1], b.shape[1]
    ia = torch.empty(rows, n, dtype=torch.int64)
    ib = torch.empty(rows, m, dtype=torch.int64)
    k = max(1, min(torch.get_num_threads(), rows))
    bounds = [rows * q // k for q in range(k + 1)]
    _run([
        (lambda lo=lo, hi=hi: lib.nearest_both(rows, n, m, _ptr(a), _ptr(b), _ptr(ia), _ptr(ib), lo, hi))
        for lo, hi in zip(bounds[:-1], bounds[1:], strict=True) if hi > lo
    ])  # fmt: skip
    return ia, ib
