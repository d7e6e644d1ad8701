"""Preprocessing throughput on the built-in collection: per-step seconds per shape, shapes per second
with 1 and 2 Dask workers (the real flow: Prefect server on loopback, LocalCluster, Zarr store).

    .venv/bin/python bench/bench_preprocess.py [--count 40] [--family chair]

Writes bench/results/preprocess.md (a Markdown table the README includes).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import yaml

from flows.cluster import dask_task_runner
from flows.environment import apply_quiet_env
from flows.runtime import prefect_api

apply_quiet_env()

RESULTS = Path(__file__).parent / "results" / "preprocess.md"
STEPS = ("clean", "watertight", "normalise", "simplify", "surface", "occupancy", "total")


def run_once(root: Path, family: str, count: int, workers: int) -> dict:
    from flows.preprocess import preprocess_flow
    from pipeline import store
    from pipeline.catalog import load_catalog

    catalog_file = root / f"catalog-{workers}.yaml"
    catalog_file.write_text(
        yaml.safe_dump(
            {
                "data_root": f"data-{workers}",
                "catalogs": {"bench": {"source": {"kind": "procedural", "family": family, "count": count, "seed": 0}}},
            }
        )
    )
    started = time.perf_counter()
    summary = preprocess_flow.with_options(task_runner=dask_task_runner(n_workers=workers))(
        catalog_name="bench", catalog_file=str(catalog_file), show_progress=False
    )
    wall = time.perf_counter() - started
    catalog = load_catalog(catalog_file, "bench")
    steps = {step: [] for step in STEPS}
    for attrs in store.list_records(catalog.store_path, "shapes").values():
        for step in STEPS:
            steps[step].append(attrs["stats"]["seconds"][step])
    return {
        "workers": workers,
        "wall": wall,
        "processed": summary["processed"],
        "failed": len(summary["failed"]),
        "steps": {k: statistics.mean(v) for k, v in steps.items()},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=40)
    parser.add_argument("--family", default="chair")
    args = parser.parse_args()
    results = []
    with tempfile.TemporaryDirectory() as tmp, prefect_api():
        for workers in (1, 2):
            results.append(run_once(Path(tmp), args.family, args.count, workers))
            print(results[-1])
    machine = platform.processor() or platform.machine()
    lines = [
        f"Preprocessing {args.count} built-in `{args.family}` shapes (16,384 surface + 100,000 occupancy "
        f"points each); flow wall time includes the LocalCluster start. Machine: {machine}, "
        f"{os.cpu_count()} cores; `python bench/bench_preprocess.py`, {time.strftime('%Y-%m-%d')}.",
        "",
        "| workers | shapes | failed | flow wall (s) | shapes / s | "
        + " | ".join(f"{s} (s/shape)" for s in STEPS)
        + " |",
        "|---|---|---|---|---|" + "---|" * len(STEPS),
    ]
    for r in results:
        lines.append(
            f"| {r['workers']} | {r['processed']} | {r['failed']} | {r['wall']:.1f} | "
            f"{r['processed'] / r['wall']:.2f} | " + " | ".join(f"{r['steps'][s]:.3f}" for s in STEPS) + " |"
        )
    lines += [
        "",
        "Occupancy (100,000 winding-number queries per shape) is most of the work. libigl's fast winding number "
        "runs on every hardware thread inside one call, so one worker already keeps both cores busy: on 2 cores "
        "a second worker adds contention, not throughput (per-shape seconds roughly double). More cores or "
        "machines (`--dask-address`) are where more workers pay.",
    ]
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
