"""The `shapeflow` command: one subcommand per stage, plus the whole pipeline and its status.

Every subcommand that runs a flow gets a Prefect API (the user's, or a loopback server for the
duration of the command) and a Dask task runner (a LocalCluster, or --dask-address).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from flows.runtime import apply_quiet_env

apply_quiet_env()  # before Prefect is imported anywhere below


def _add_common(parser: argparse.ArgumentParser, dask: bool = True) -> None:
    parser.add_argument("catalog", help="catalog name in the catalog file (the built-in one is `demo`)")
    parser.add_argument("--catalog-file", default="data_catalog.yaml", help="path of data_catalog.yaml")
    if dask:
        parser.add_argument("--dask-address", default=None,
                            help="address of an existing Dask scheduler (tcp://host:8786); "
                                 "default: a LocalCluster on this machine")
        parser.add_argument("--workers", type=int, default=2, help="LocalCluster worker processes")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _print_preprocess(summary: dict) -> None:
    print(f"preprocess {summary['catalog']}: {summary['listed']} shapes listed, "
          f"{summary['processed']} processed, {summary['skipped']} unchanged, "
          f"{len(summary['failed'])} failed, {len(summary['gone'])} gone  ({summary['seconds']:.1f} s)")
    if summary["shape_seconds"]:
        mean = sum(summary["shape_seconds"]) / len(summary["shape_seconds"])
        print(f"  {mean:.2f} s of work per processed shape")
    for failure in summary["failed"]:
        print(f"  FAILED {failure['source']}: {failure['reason']}")
    for shape_id in summary["gone"]:
        print(f"  gone (no longer in the catalog, data kept): {shape_id}")
    print(f"  store: {summary['store']}")


def cmd_preprocess(args: argparse.Namespace) -> int:
    from flows.preprocess import preprocess_flow
    from flows.runtime import dask_task_runner, prefect_api

    with prefect_api():
        summary = preprocess_flow.with_options(
            task_runner=dask_task_runner(args.dask_address, args.workers)
        )(
            catalog_name=args.catalog, catalog_file=args.catalog_file, chunk_size=args.chunk_size,
            fail_on_error=args.fail_on_error, retry_failed=args.retry_failed,
            show_progress=not args.no_progress,
        )
    _print_preprocess(summary)
    if args.summary_json:
        Path(args.summary_json).write_text(json.dumps(summary, indent=2, default=str))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="shapeflow",
        description="ShapeFlow pipeline: learnable deformation spaces among 3D shapes, on Prefect + Dask.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("preprocess", help="repair, normalise, simplify and sample every shape into Zarr")
    _add_common(p)
    p.add_argument("--chunk-size", type=int, default=4, help="shapes per Dask task")
    p.add_argument("--fail-on-error", action="store_true", help="exit non-zero when any shape failed")
    p.add_argument("--retry-failed", action="store_true", help="retry shapes that failed before")
    p.add_argument("--summary-json", default=None, help="also write the run summary to this JSON file")
    p.set_defaults(func=cmd_preprocess)
    return parser


def main(argv: list[str] | None = None) -> int:
    from pipeline.errors import ShapeFlowError

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ShapeFlowError as exc:
        print(f"shapeflow {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"shapeflow {args.command}: interrupted; rerun the same command to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
