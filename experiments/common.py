"""What the experiments share: the work folder, the built-in collections, the CLI, the results' header."""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "results"
#: The work folder's default: under the repository's data root (ignored by git), beside the pipeline's data.
DEFAULT_WORK = ROOT / "data" / "experiments"

COLLECTIONS = {
    # name: (family, count, seed) as the catalogs `demo` and `demo_tables` define them
    "chairs": ("chair", 40, 0),
    "tables": ("table", 24, 0),
}

_work = [DEFAULT_WORK]


def add_work_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--work",
        type=Path,
        default=DEFAULT_WORK,
        help=f"folder of the cached collections, checkpoints and runs (default {DEFAULT_WORK.relative_to(ROOT)})",
    )


def experiment_parser(doc: str, result: str) -> argparse.ArgumentParser:
    """An experiment's command line: `doc` as its help, `--out` (default experiments/results/RESULT), `--work`."""
    parser = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=RESULTS / result, help="the Markdown file written")
    add_work_option(parser)
    return parser


def parse(parser: argparse.ArgumentParser, argv: list[str] | None) -> argparse.Namespace:
    """The arguments, with their work folder made this process's (`use_work`)."""
    args = parser.parse_args(argv)
    use_work(args.work)
    return args


def use_work(folder: Path) -> Path:
    """Make `folder` the work folder of this process (created); returns it."""
    _work[0] = Path(folder).resolve()
    _work[0].mkdir(parents=True, exist_ok=True)
    return _work[0]


def work(*parts: str) -> Path:
    """A path under the work folder."""
    return _work[0].joinpath(*parts)


@contextlib.contextmanager
def scratch(name: str) -> Iterator[Path]:
    """A folder under the work folder for one throwaway run, removed afterwards."""
    folder = work("scratch", f"{name}-{os.getpid()}")
    folder.mkdir(parents=True, exist_ok=True)
    try:
        yield folder
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def shown(path: Path) -> str:
    """`path` as a result names it: relative to the repository when it lies inside."""
    path = Path(path).resolve()
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def machine() -> str:
    """The machine, for a result's header line."""
    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores"


def today() -> str:
    return time.strftime("%Y-%m-%d")


# ------------------------------------------------------------------------------------------ collections
def build_collection(name: str) -> Path:
    """{sid/points, sid/labels, sid/vertices, sid/faces} of a built-in collection, as the pipeline preprocesses
    it (the demo catalog's settings), cached as WORK/NAME.npz."""
    path = work(f"{name}.npz")
    if path.exists():
        return path
    # Imported only to build: a cached collection needs no mesh library (the GPU machine has none).
    from pipeline.shapes.procedural import generate_shape
    from pipeline.stages.preprocess import PreprocessConfig, preprocess_shape

    path.parent.mkdir(parents=True, exist_ok=True)
    family, count, seed = COLLECTIONS[name]
    # The demo catalog's preprocess settings; occupancy is not used here (its draw is independent of the
    # surface samples', so a small count changes nothing else).
    cfg = PreprocessConfig(simplify_ratio=0.1, n_surface=16384, n_occupancy=1000)
    arrays = {}
    t0 = time.perf_counter()
    for index in range(count):
        sid = f"{family}_{index:04d}"
        p = preprocess_shape(generate_shape(family, index, seed), cfg)
        arrays[f"{sid}/points"] = p.surface_points
        arrays[f"{sid}/labels"] = p.surface_labels
        arrays[f"{sid}/vertices"] = p.vertices
        arrays[f"{sid}/faces"] = p.faces
    np.savez(path, **arrays)
    print(f"{name}: {count} shapes in {time.perf_counter() - t0:.0f} s -> {path}", flush=True)
    return path


def load_collection(name: str) -> dict[str, dict[str, np.ndarray]]:
    with np.load(build_collection(name)) as data:
        out: dict[str, dict[str, np.ndarray]] = {}
        for key in data.files:
            sid, _, part = key.partition("/")
            out.setdefault(sid, {})[part] = data[key]
    return out


# ---------------------------------------------------------------------------------------------- the CLI
def shapeflow(*args: str, cwd: Path) -> None:
    """Run `shapeflow ARGS...` (the command installed beside this Python) in `cwd`; its output passes through."""
    command = [str(Path(sys.executable).parent / "shapeflow"), *args, "--no-progress"]
    print("$ shapeflow " + " ".join(args), flush=True)
    env = {**os.environ, "OMP_WAIT_POLICY": os.environ.get("OMP_WAIT_POLICY", "PASSIVE")}
    subprocess.run(command, cwd=cwd, env=env, check=True)


def write_result(out: Path, text: str) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    print(text)
