"""The fused CPU engine for fixed-grid RK4 legs (`_fused/fused_flow.c`), and when the deformer uses it.

The light flow network is too small for a framework: eager PyTorch runs each layer of each of the 32
evaluations of a training step as a separate kernel over a (B N, 64) tensor that does not fit in the cache,
so most of a step is memory traffic and per-call overhead. The C engine integrates tiles of points through
a whole leg with their activations in registers, and computes the backward pass of the solve by hand (from
the tape the forward keeps, or per tile by solving the leg again), the same gradients autograd would give
through the solver. Tiles are split between `torch.get_num_threads()` threads (the ctypes calls release
the GIL).

Targets. The source is compiled once per instruction set, as numeric libraries ship CPU kernels (ATen's
DEFAULT / AVX2 / AVX-512): `TARGETS` gives each its compiler flags, its vector width and the register
blocks measured best for it (bench/tune_engine.py). The best target the CPU runs is chosen at run time
from its feature flags; `SHAPEFLOW_CPU_CAPABILITY=avx2` (or `baseline`, ...) lowers the choice, so an
AVX-512 machine runs and measures the AVX2 build.

Modes (`SHAPEFLOW_FUSED`): `auto` (the default) uses the engine where it is faster: the first time a
network shape, gradient mode and size meets a machine, one leg is timed on the engine and on the torch
path and the faster is kept (the result cached beside the built library, keyed by CPU, target, network,
size and threads; said once in the log and in `shapeflow --version`). `require` always uses the engine
and fails where it cannot be built (the engine's tests use it, so that they cannot pass with the engine
silently skipped). `0` (or off / false / no) runs everything on the torch path (torchdiffeq), with the
same results up to float rounding; so does a machine without a C compiler, with one warning.

The build: the system C compiler (`$CC`, else `cc`, gcc, clang) into a cache folder (`$SHAPEFLOW_CACHE_DIR`,
else `$XDG_CACHE_HOME/shapeflow` or `~/.cache/shapeflow`, else a folder in the temporary directory when
those cannot be written), keyed by the source, the target, the compiler and the CPU, under a file lock (so
parallel workers build it once) and loaded with ctypes; `prepare()` does it before work is handed out.

Used when: CPU, float32, solver "rk4" (torchdiffeq's 3/8 rule, the same arithmetic), no adjoint while
gradients are recorded, a field that is not divergence-free (mirror symmetry is supported), ELU / ReLU /
LeakyReLU, hidden widths multiples of 16, at most 8 layers.
"""

from __future__ import annotations

import ctypes
import fcntl
import functools
import hashlib
import json
import logging
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import warnings
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

log = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("_fused") / "fused_flow.c"
MAX_LAYERS = 8
ACTIVATIONS = {"elu": 0, "relu": 1, "leakyrelu": 2}
_FLAGS = ("-O3", "-std=gnu11", "-fPIC", "-shared")
MODES = ("off", "auto", "require")
PROBE_POINTS = 8192  # the timing guard measures a leg of at most this many points (cost is linear above)
Probe = Callable[[object, int, bool], tuple[float, float]]  # (cfg, points, grad) -> (engine s, torch s)
TAPE_BUDGET = 1 << 30  # bytes of kept tape per leg; a larger leg's backward solves it again instead


@dataclass(frozen=True)
class Target:
    """One build of the engine: the instruction set it is compiled for and its register blocking (the
    defaults: portable C at the compiler's default instruction set, blocks measured best for 4-8 floats)."""

    name: str
    about: str
    vl: int  # floats per vector
    machines: tuple[str, ...] = ()  # platform.machine() values it exists on ((): every machine)
    arch: tuple[tuple[str, ...], ...] = ((),)  # compiler flags selecting the instruction set, tried in turn
    needs: tuple[str, ...] = ()  # CPU feature flags (/proc/cpuinfo) the code uses
    tile: int = 16  # points integrated together
    pb: int = 4  # points per register block of the dense products
    nb: int = 2  # vectors of outputs per register block
    rb: int = 4  # rows of a weight gradient per register block
    keep_tape: bool = True  # the forward keeps every evaluation for the backward (else the backward solves again)

    def defines(self) -> list[str]:
        return [f"-DVL={self.vl}", f"-DTILE={self.tile}", f"-DPB={self.pb}", f"-DNB={self.nb}", f"-DRB={self.rb}"]


_X86 = ("x86_64", "AMD64", "amd64")
_V3 = ("avx", "avx2", "fma", "bmi1", "bmi2", "f16c", "movbe", "abm")  # x86-64-v3 (abm: lzcnt)
_V3_FLAGS = ("-mavx", "-mavx2", "-mfma", "-mbmi", "-mbmi2", "-mf16c", "-mmovbe", "-mlzcnt")
_V4 = ("avx512f", "avx512bw", "avx512cd", "avx512dq", "avx512vl")
# Best first. Blocks: AVX-512's 4 points x 4 vectors of 16 floats use 16 of its 32 registers as
# accumulators; AVX2 has 16 registers of 8 floats, so its blocks are smaller
# (bench/results/engine_tuning_avx2.md). The second set of flags is for compilers older than the level names.
TARGETS = (
    Target(
        name="avx512",
        about="AVX-512, 16-float vectors",
        vl=16,
        machines=_X86,
        arch=(("-march=x86-64-v4",), _V3_FLAGS + tuple(f"-m{f}" for f in _V4)),
        needs=_V3 + _V4,
        nb=4,
        keep_tape=False,
    ),
    Target(
        name="avx2",
        about="AVX2 + FMA, 8-float vectors",
        vl=8,
        machines=_X86,
        arch=(("-march=x86-64-v3",), _V3_FLAGS),
        needs=_V3,
    ),
    Target(name="neon", about="NEON, 4-float vectors", vl=4, machines=("aarch64", "arm64")),
    Target(name="baseline", about="the compiler's default instruction set, 4-float vectors", vl=4),
)
TARGET_NAMES = tuple(t.name for t in TARGETS)

_lock = threading.RLock()
_libs: dict[str, ctypes.CDLL] = {}
_lib_errors: dict[str, str] = {}
_enabled = True  # set_enabled / disabled(): the process's own switch, over the mode
_target_override: str | None = None  # using_target()
_forced: bool | None = None  # while the guard times one path against the other
_choices: dict[str, bool] = {}  # the guard's decisions in this process, by key
_pool: ThreadPoolExecutor | None = None
_pool_key: tuple[int, int] = (0, 0)  # (process id, threads): a forked child builds its own pool


def mode() -> str:
    """`SHAPEFLOW_FUSED`: off, auto (the default; 1 / on / true too) or require."""
    raw = os.environ.get("SHAPEFLOW_FUSED", "auto").strip().lower()
    if raw in ("0", "false", "no", "off"):
        return "off"
    if raw in ("", "1", "true", "yes", "on", "auto"):
        return "auto"
    if raw == "require":
        return "require"
    raise ValueError(f"SHAPEFLOW_FUSED={raw!r}: use one of {MODES} (or 0 / 1)")


# ---------------------------------------------------------------------------------------------- targets
@functools.cache
def cpu_features() -> frozenset[str]:
    """The CPU's feature flags as /proc/cpuinfo lists them (x86 `flags`, ARM `Features`); empty elsewhere."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return frozenset()
    for line in lines:
        name, _, value = line.partition(":")
        if name.strip() in ("flags", "Features"):
            return frozenset(value.split())
    return frozenset()


@functools.cache
def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            name, _, value = line.partition(":")
            if name.strip() in ("model name", "CPU part"):
                return value.strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def runnable_targets() -> list[Target]:
    """The targets this CPU can run, best first (every machine runs `baseline`)."""
    features, machine = cpu_features(), platform.machine()
    return [t for t in TARGETS if (not t.machines or machine in t.machines) and all(f in features for f in t.needs)]


def target_named(name: str) -> Target:
    for t in TARGETS:
        if t.name == name:
            return t
    raise ValueError(f"unknown engine target {name!r}; the targets are {TARGET_NAMES}")


def active_target() -> Target:
    """The target this process uses: the best the CPU runs, lowered by `SHAPEFLOW_CPU_CAPABILITY`."""
    runnable = runnable_targets()
    wanted = _target_override or os.environ.get("SHAPEFLOW_CPU_CAPABILITY", "").strip().lower()
    if not wanted:
        return runnable[0]
    target = target_named(wanted)
    if target in runnable:
        return target
    if _target_override:
        raise ValueError(f"this CPU cannot run the {wanted} engine (it runs {[t.name for t in runnable]})")
    best = runnable[0]
    warnings.warn(f"SHAPEFLOW_CPU_CAPABILITY={wanted}: this CPU cannot run it; using {best.name}", stacklevel=2)
    return best


@contextmanager
def using_target(name: str):
    """Run the block on the named target (for tests and benchmarks); it must be one the CPU runs."""
    global _target_override
    target_named(name)
    old, _target_override = _target_override, name
    try:
        active_target()
        yield
    finally:
        _target_override = old


# ------------------------------------------------------------------------------------------------ build
def _writable(folder: Path) -> bool:
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return False
    return os.access(folder, os.W_OK | os.X_OK)


def cache_dir() -> Path:
    """Where built engines live: $SHAPEFLOW_CACHE_DIR, else the user's cache folder, else (neither can be
    written, as with a read-only home) a folder of this user's in the temporary directory."""
    if os.environ.get("SHAPEFLOW_CACHE_DIR"):
        preferred = Path(os.environ["SHAPEFLOW_CACHE_DIR"])
    else:
        preferred = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "shapeflow"
    if _writable(preferred):
        return preferred
    return Path(tempfile.gettempdir()) / f"shapeflow-cache-{os.getuid()}"


def _compiler() -> str | None:
    cc = os.environ.get("CC", "cc")
    return shutil.which(cc) or shutil.which("gcc") or shutil.which("clang")


@functools.cache
def _cpu_signature() -> str:
    """The CPU model and feature flags: a cache shared by machines with different CPUs must not hand one
    of them code it cannot run, nor another CPU's timing."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return platform.processor()
    keep = [ln for ln in lines if ln.split(":")[0].strip() in ("model name", "flags", "Features", "CPU part")]
    return "\n".join(sorted(set(keep)))


@contextmanager
def _cache_lock(folder: Path):
    """An exclusive lock on the cache folder (a kernel flock: released if the holder dies)."""
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / ".lock", "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _library_key(cc: str, target: Target) -> str:
    version = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30).stdout
    ident = repr((_FLAGS, target, version, platform.machine(), _cpu_signature()))
    return hashlib.sha256(SOURCE.read_bytes() + ident.encode()).hexdigest()[:16]


def _build(cc: str, target: Target, rebuild: bool = False) -> Path:
    """The target's engine in the cache, compiled if missing (under the cache lock, with an atomic rename,
    so concurrent processes build it once and never load half a file)."""
    folder = cache_dir()
    out = folder / f"fused_flow-{target.name}-{_library_key(cc, target)}.so"
    if out.is_file() and not rebuild:
        return out
    with _cache_lock(folder):
        if out.is_file() and not rebuild:  # built by another process while this one waited
            return out
        fd, tmp = tempfile.mkstemp(prefix=".build-", suffix=".so", dir=folder)
        os.close(fd)
        try:
            for arch in target.arch:
                cmd = [cc, *_FLAGS, *arch, *target.defines(), "-o", tmp, str(SOURCE)]
                proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
                if proc.returncode == 0:
                    os.replace(tmp, out)
                    return out
            raise RuntimeError(f"{cc} failed on {SOURCE.name} for {target.name}: {proc.stderr.strip()[-500:]}")
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)


def _load(path: Path, target: Target) -> ctypes.CDLL:
    lib = ctypes.CDLL(str(path))
    p, i = ctypes.c_void_p, ctypes.c_int
    lib.leg_forward.argtypes = [p, p, i, i, p, p, p, p, p, p, i, p, i, i]
    lib.leg_backward.argtypes = [p, p, i, i, p, p, p, p, p, p, p, i, p, p, p, p, p, i, i]
    lib.tape_size.argtypes = [p, i]
    lib.tape_size.restype = ctypes.c_int64
    lib.nearest_both.argtypes = [i, i, i, p, p, p, p, i, i]
    lib.buffer_sizes.argtypes = [p, p, p]
    lib.engine_info.argtypes = [p]
    for f in (lib.leg_forward, lib.leg_backward, lib.nearest_both, lib.buffer_sizes, lib.engine_info):
        f.restype = i
    info = torch.zeros(5, dtype=torch.int32)
    lib.engine_info(info.data_ptr())
    built = tuple(info.tolist())
    if built != (target.vl, target.tile, target.pb, target.nb, target.rb):
        raise OSError(f"{path.name} was built as (VL, TILE, PB, NB, RB) = {built}, not as the {target.name} target")
    lib.tile = target.tile
    lib.target = target
    lib.path = path
    return lib


def _load_target(tgt: Target) -> ctypes.CDLL | None:
    """The target's engine, built and loaded once per process; None (its error kept) when that fails."""
    if tgt.name in _libs or tgt.name in _lib_errors:
        return _libs.get(tgt.name)
    with _lock:
        if tgt.name not in _libs and tgt.name not in _lib_errors:
            try:
                cc = _compiler()
                if cc is None:
                    raise RuntimeError("no C compiler found (set $CC)")
                try:
                    _libs[tgt.name] = _load(_build(cc, tgt), tgt)
                except OSError:  # a damaged file in the cache: build it again, once
                    _libs[tgt.name] = _load(_build(cc, tgt, rebuild=True), tgt)
            except (OSError, RuntimeError, subprocess.SubprocessError) as exc:
                _lib_errors[tgt.name] = str(exc)
    return _libs.get(tgt.name)


def library(target: str | None = None) -> ctypes.CDLL | None:
    """The loaded engine for `target` (default: the active one, or where its build fails, as with a compiler
    that does not know its instruction set, the next target down the CPU's list), building it on first use;
    None (with one warning) when none can be built, unless SHAPEFLOW_FUSED=require, where that raises."""
    if target or _target_override:
        candidates = [target_named(target) if target else active_target()]
    else:
        runnable, active = runnable_targets(), active_target()
        candidates = runnable[runnable.index(active) :]
    for tgt in candidates:
        lib = _load_target(tgt)
        if lib is not None:
            return lib
    errors = "; ".join(f"{t.name}: {_lib_errors[t.name]}" for t in candidates)
    if mode() == "require":
        raise RuntimeError(f"SHAPEFLOW_FUSED=require, but the engine cannot be built ({errors})")
    if errors not in _warned:
        _warned.add(errors)
        warnings.warn(f"fused CPU engine unavailable, using the torch path: {errors}", stacklevel=3)
    return None


_warned: set[str] = set()


def prepare() -> ctypes.CDLL | None:
    """Find or build the active engine now (before work is handed to parallel workers or forked children,
    which then only load it); None where it is off or cannot be built."""
    if mode() == "off" or not _enabled:
        return None
    return library()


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


@contextmanager
def forced(engine: bool):
    """Run the block on the engine (True) or the torch path (False) wherever the engine supports the
    configuration, whatever the mode and the timing guard say (for timings: the guard's own, benchmarks)."""
    global _forced
    old, _forced = _forced, bool(engine)
    try:
        yield
    finally:
        _forced = old


def _static_support(cfg, points: Tensor, grad: bool) -> bool:
    return (
        points.device.type == "cpu"
        and points.dtype == torch.float32
        and cfg.solver == "rk4"
        and not (cfg.adjoint and grad)
        and not cfg.divergence_free
        and cfg.activation in ACTIVATIONS
        and len(cfg.widths) <= MAX_LAYERS
        and all(w % 16 == 0 for w in cfg.widths)
    )


def supports(cfg, points: Tensor, grad: bool, probe: Probe | None = None) -> bool:
    """Whether a leg of a model with FlowConfig `cfg` on `points` runs on the fused engine: a configuration
    it supports, built, and (mode auto) not slower here than the torch path. `probe` times one leg on
    both paths (the deformer's `time_leg`) where no decision is recorded yet; without it such a
    configuration stays on the torch path."""
    if not _enabled or not _static_support(cfg, points, grad):
        return False
    if _forced is not None:
        return _forced
    how = mode()
    if how == "off" or library() is None:
        return False
    return how == "require" or _engine_wins(cfg, points.shape[0] * points.shape[1], grad, probe)


# ------------------------------------------------------------------------------------------------ guard
def _size_bucket(points: int) -> int:
    return min(max(points, 1), PROBE_POINTS).bit_length()


def _guard_key(cfg, points: int, grad: bool) -> str:
    lib = library()
    shape = f"{' x '.join(map(str, cfg.widths))} {cfg.activation}, latent {cfg.latent_size}" + (
        ", x fed to every layer" if cfg.skip_input else ""
    )
    shape += f", mirror {cfg.symmetry_plane}" if cfg.symmetry_plane else ""
    cpu = hashlib.sha256(_cpu_signature().encode()).hexdigest()[:12]
    return (
        f"{cpu}|{lib.path.name}|{shape}|{'train' if grad else 'solve'}|points<2^{_size_bucket(points)}"
        f"|threads={torch.get_num_threads()}"
    )


def _engine_wins(cfg, points: int, grad: bool, probe: Probe | None) -> bool:
    """The timing guard: whether the engine beats the torch path for this network, gradient mode, size and
    thread count on this CPU: measured once per machine (cached beside the built engines), said once."""
    key = _guard_key(cfg, points, grad)
    if key in _choices:
        return _choices[key]
    with _lock:
        if key not in _choices:
            folder = cache_dir()
            table = folder / "engine-choices.json"
            entry = None
            try:
                with _cache_lock(folder):
                    entry = _read_choices(table).get(key)
                    if entry is None:
                        if probe is None:
                            return False
                        entry = _measure(cfg, points, grad, probe)
                        _write_choices(table, {**_read_choices(table), key: entry})
            except OSError as exc:  # a cache that cannot be written (disk full, ...): decided for this process only
                warnings.warn(f"fused CPU engine: cannot record its timing in {table} ({exc})", stacklevel=3)
                if entry is None and probe is None:
                    return False
                entry = entry or _measure(cfg, points, grad, probe)
            _choices[key] = entry["engine"]
            _say_choice(key, entry)
    return _choices[key]


def _measure(cfg, points: int, grad: bool, probe: Probe) -> dict:
    engine_s, torch_s = probe(cfg, points, grad)
    return {"engine_s": engine_s, "torch_s": torch_s, "engine": engine_s <= torch_s}


def _read_choices(table: Path) -> dict:
    """The recorded decisions; an unreadable file or a malformed entry counts as not measured."""
    try:
        data = json.loads(table.read_text())
    except (OSError, ValueError):
        return {}
    if not isinstance(data, dict):
        return {}
    return {
        k: v
        for k, v in data.items()
        if isinstance(v, dict)
        and isinstance(v.get("engine"), bool)
        and all(isinstance(v.get(f), float) and v[f] > 0 for f in ("engine_s", "torch_s"))
    }


def _write_choices(table: Path, known: dict) -> None:
    tmp = table.with_name(f".{table.name}.{os.getpid()}")
    tmp.write_text(json.dumps(known, indent=1, sort_keys=True))
    os.replace(tmp, table)


_said: list[str] = []


def _say_choice(key: str, entry: dict) -> None:
    what = key.split("|")
    target = what[1].split("-")[1]  # fused_flow-TARGET-KEY.so
    line = (
        f"fused CPU engine ({target}) {'used' if entry['engine'] else 'NOT used (slower here)'} "
        f"for {what[3]} legs of {what[2]} ({what[4]}, {what[5]}): {entry['engine_s'] * 1e3:.1f} ms against "
        f"the torch path's {entry['torch_s'] * 1e3:.1f} ms"
    )
    if line not in _said:
        _said.append(line)
        log.info(line)


def choices_made() -> list[str]:
    """The guard's decisions of this process, one line each (for the run log)."""
    return list(_said)


def describe() -> str:
    """One paragraph on the engine of this machine (for `shapeflow --version`)."""
    how = mode()
    if how == "off" or not _enabled:
        return "fused CPU engine: off (SHAPEFLOW_FUSED=0): every leg runs on the torch path"
    target = active_target()
    runs = ", ".join(t.name for t in runnable_targets())
    try:
        lib = library()
    except RuntimeError as exc:
        return f"fused CPU engine: {exc}"
    if lib is None:
        return f"fused CPU engine: unavailable ({_lib_errors.get(target.name)}): the torch path runs"
    target = lib.target  # the active target, or the one below it that could be built
    lines = [
        f"fused CPU engine: {target.name} ({target.about}) on {cpu_model()}; this CPU runs {runs}; mode {how}",
        f"  built: {lib.path}",
    ]
    known = _read_choices(cache_dir() / "engine-choices.json")
    mine = [(k.split("|"), v) for k, v in sorted(known.items()) if k.split("|")[1] == lib.path.name]
    for what, v in mine:
        pick = "engine" if v["engine"] else "torch path"
        lines.append(
            f"  {what[3]} legs of {what[2]} at {what[4]}, {what[5]}: {pick} "
            f"({v['engine_s'] * 1e3:.1f} ms vs torch path {v['torch_s'] * 1e3:.1f} ms)"
        )
    if not mine:
        lines.append("  timing guard: nothing measured yet (each network shape is timed on its first use)")
    return "\n".join(lines)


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

    def pack(self, lib: ctypes.CDLL) -> Tensor:
        """The parameters as one flat buffer, its size checked against what the C side will read."""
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
        packed = torch.cat(parts).contiguous()
        sizes = torch.zeros(2, dtype=torch.int64)
        if lib.buffer_sizes(_ptr(self.meta), _ptr(sizes), _ptr(sizes) + 8) != 0:
            raise RuntimeError(f"the fused engine refuses the network layout {self.meta.tolist()}")
        if sizes.tolist() != [packed.numel(), self.grad_size()]:
            raise RuntimeError(
                f"the fused engine reads {sizes.tolist()} floats of parameters and gradients, the Python side "
                f"lays out {[packed.numel(), self.grad_size()]}: the C source and fused.py disagree"
            )
        return packed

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


class _TapePool:
    """Kept tapes' buffers, reused from step to step: a fresh 70 MB buffer per leg costs more in page
    faults (first touch) than solving the leg again would."""

    def __init__(self, budget: int = 2 * TAPE_BUDGET):
        self.free: list[Tensor] = []
        self.budget = budget

    def take(self, numel: int) -> Tensor:
        with _lock:
            for k, buf in enumerate(self.free):
                if buf.numel() >= numel:
                    return self.free.pop(k)[:numel]
        return torch.empty(numel)

    def give_back(self, tape: Tensor) -> None:
        base = tape._base if tape._base is not None else tape
        with _lock:
            if 4 * (base.numel() + sum(b.numel() for b in self.free)) <= self.budget:
                self.free.append(base)
                self.free.sort(key=Tensor.numel)


_tapes = _TapePool()


class _Leg(torch.autograd.Function):
    @staticmethod
    def forward(ctx, layout: MLPLayout, x: Tensor, a: Tensor, d: Tensor, scale: Tensor, grid: Tensor, *params):
        lib = library()
        x, a, d, scale = (t.detach().contiguous() for t in (x, a, d, scale))
        packed = layout.pack(lib)
        b, n = x.shape[0], x.shape[1]
        out = torch.empty_like(x)
        tiles = b * -(-n // lib.tile)
        steps = len(grid) - 1
        per_tile = lib.tape_size(_ptr(layout.meta), steps)
        keep = layout.keep_tape and lib.target.keep_tape and 4 * per_tile * tiles <= TAPE_BUDGET
        tapes = _tapes.take(tiles * per_tile) if keep else torch.empty(0)
        tape_ptr = _ptr(tapes) if keep else None

        def call(lo: int, hi: int):
            return lambda: lib.leg_forward(
                *(_ptr(layout.meta), _ptr(packed), b, n, _ptr(x), _ptr(out)),
                *(_ptr(a), _ptr(d), _ptr(scale), _ptr(grid), steps, tape_ptr, lo, hi),
            )

        _run([call(lo, hi) for lo, hi in _threads(tiles)])
        ctx.layout, ctx.lib, ctx.kept = layout, lib, keep
        ctx.save_for_backward(x, a, d, scale, grid, packed, tapes)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, g_out: Tensor):
        lib = ctx.lib  # the forward's build, whatever the target is now
        x, a, d, scale, grid, packed, tapes = ctx.saved_tensors
        layout: MLPLayout = ctx.layout
        g_out = g_out.contiguous()
        b, n = x.shape[0], x.shape[1]
        ranges = _threads(b * -(-n // lib.tile))
        g_x = torch.empty_like(x)
        k = len(ranges)
        grads = torch.zeros(k, layout.grad_size())
        g_a = torch.zeros(k, *a.shape)
        g_d = torch.zeros(k, *d.shape)
        g_s = torch.zeros(k, b)
        tape_ptr = _ptr(tapes) if ctx.kept else None

        def call(r: int, lo: int, hi: int):
            return lambda: lib.leg_backward(
                *(_ptr(layout.meta), _ptr(packed), b, n, _ptr(x), _ptr(g_out), _ptr(g_x)),
                *(_ptr(a), _ptr(d), _ptr(scale), _ptr(grid), len(grid) - 1, tape_ptr),
                *(_ptr(grads[r]), _ptr(g_a[r]), _ptr(g_d[r]), _ptr(g_s[r]), lo, hi),
            )

        _run([call(r, lo, hi) for r, (lo, hi) in enumerate(ranges)])
        if ctx.kept:  # a second backward (retain_graph) solves the leg again: the buffer is reused
            ctx.kept = False
            _tapes.give_back(tapes)
        g_params = layout.unpack_grads(grads.sum(0))
        return (None, g_x, g_a.sum(0), g_d.sum(0), g_s.sum(0), None, *g_params)


def solve_leg(
    net, points: Tensor, a: Tensor, d: Tensor, scale: Tensor, grid: Tensor, mirror_axis: int | None = None
) -> Tensor:
    """x(t1) of dx/dt = h(x, A + t D) * scale on the fixed grid (RK4, 3/8 rule), on the fused engine.

    net: the FlowMLP g; points (B, N, 3); a, d: latent contexts (B, S); scale (B,); grid (steps + 1,);
    mirror_axis: h = g, or with an axis h(x) = (g(x) + R g(Rx)) / 2 (R reflects that axis)."""
    layout = MLPLayout(net, mirror_axis)
    inputs = (points, a, d, scale, *layout.params())
    layout.keep_tape = torch.is_grad_enabled() and any(t.requires_grad for t in inputs)
    return _Leg.apply(layout, points, a, d, scale, grid.contiguous(), *layout.params())


def nearest_supported(a: Tensor, b: Tensor) -> bool:
    if not (_enabled and a.device.type == "cpu" and a.dtype == b.dtype == torch.float32):
        return False
    return _forced if _forced is not None else mode() != "off" and library() is not None


def nearest_both(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """Nearest-neighbour indices both ways: a (B, N, 3), b (B, M, 3) -> (B, N) into b, (B, M) into a."""
    lib = library()
    a, b = a.detach().contiguous(), b.detach().contiguous()
    rows, n, m = a.shape[0], a.shape[1], b.shape[1]
    ia = torch.empty(rows, n, dtype=torch.int64)
    ib = torch.empty(rows, m, dtype=torch.int64)
    k = max(1, min(torch.get_num_threads(), rows))
    bounds = [rows * q // k for q in range(k + 1)]

    def call(lo: int, hi: int):
        return lambda: lib.nearest_both(rows, n, m, _ptr(a), _ptr(b), _ptr(ia), _ptr(ib), lo, hi)

    _run([call(lo, hi) for lo, hi in zip(bounds[:-1], bounds[1:], strict=True) if hi > lo])
    return ia, ib
