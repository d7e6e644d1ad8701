"""The `shapeflow` command: one subcommand per stage, plus the whole pipeline and its status.

Every subcommand that runs a flow gets a Prefect API (the user's, or a loopback server for the
duration of the command) and a Dask task runner (a LocalCluster, or --dask-address).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
from pathlib import Path

from flows.runtime import apply_quiet_env

# The command prints its own summaries and clean errors; Prefect's console tracebacks would bury them
# (the Prefect API still stores every log). Set before Prefect is imported anywhere below.
os.environ.setdefault("PREFECT_LOGGING_HANDLERS_CONSOLE_LEVEL", "CRITICAL")
apply_quiet_env()


def _add_common(parser: argparse.ArgumentParser, dask: bool = True) -> None:
    parser.add_argument("catalog", help="catalog name in the catalog file (the built-in one is `demo`)")
    parser.add_argument("--catalog-file", default="data_catalog.yaml", help="path of data_catalog.yaml")
    if dask:
        parser.add_argument(
            "--dask-address",
            default=None,
            help="address of an existing Dask scheduler (tcp://host:8786); default: a LocalCluster on this machine",
        )
        parser.add_argument("--workers", type=int, default=2, help="LocalCluster worker processes")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _print_preprocess(summary: dict) -> None:
    print(
        f"preprocess {summary['catalog']}: {summary['listed']} shapes listed, "
        f"{summary['processed']} processed, {summary['skipped']} unchanged, "
        f"{len(summary['failed'])} failed, {len(summary['gone'])} gone  ({summary['seconds']:.1f} s)"
    )
    if summary["shape_seconds"]:
        mean = sum(summary["shape_seconds"]) / len(summary["shape_seconds"])
        print(f"  {mean:.2f} s of work per processed shape")
    for failure in summary["failed"]:
        print(f"  FAILED {failure['source']}: {failure['reason']}")
    for shape_id in summary["gone"]:
        print(f"  gone (no longer in the catalog, data kept): {shape_id}")
    print(f"  store: {summary['store']}")


def _run_flow(flow_fn, args: argparse.Namespace, dask: bool = True, **params):
    """Run a stage flow with a Prefect API and (for Dask stages) the Dask task runner of the arguments."""
    from flows.runtime import dask_task_runner, prefect_api

    with prefect_api():
        if dask:
            flow_fn = flow_fn.with_options(task_runner=dask_task_runner(args.dask_address, args.workers))
        return flow_fn(
            catalog_name=args.catalog,
            catalog_file=args.catalog_file,
            show_progress=not args.no_progress,
            **params,
        )


def _write_summary(args: argparse.Namespace, summary: dict) -> None:
    if getattr(args, "summary_json", None):
        Path(args.summary_json).write_text(json.dumps(summary, indent=2, default=str))


def cmd_preprocess(args: argparse.Namespace) -> int:
    from flows.preprocess import preprocess_flow

    summary = _run_flow(
        preprocess_flow,
        args,
        chunk_size=args.chunk_size,
        fail_on_error=args.fail_on_error,
        retry_failed=args.retry_failed,
    )
    _print_preprocess(summary)
    _write_summary(args, summary)
    return 0


def _print_train(summary: dict) -> None:
    if summary.get("note"):
        print(f"train {summary['catalog']}: {summary['note']} ({summary['shapes']} shapes)")
    elif summary["trained"]:
        best = summary.get("best") or {}
        print(
            f"train {summary['catalog']}: trained on {summary['shapes']} shapes ({summary['reason']}), "
            f"{summary['steps']} steps in {summary['train_seconds']:.0f} s"
        )
        if best:
            print(
                f"  best held-out Chamfer {best.get('chamfer'):.5f} = {best.get('ratio'):.3f} x the "
                f"identity map's, at step {best.get('step')}"
            )
    else:
        print(
            f"train {summary['catalog']}: model reused; {len(summary['embedded'])} new or changed shape(s) "
            f"embedded, {len(summary['removed'])} removed"
        )
    print(f"  checkpoint: {summary['checkpoint']}")


def cmd_train(args: argparse.Namespace) -> int:
    from flows.train import train_flow

    summary = _run_flow(train_flow, args, dask=False, preset=args.preset, steps=args.steps, retrain=args.retrain)
    _print_train(summary)
    _write_summary(args, summary)
    return 0


def _print_counts(stage: str, summary: dict, extra: str = "") -> None:
    total = summary.get("shapes", summary.get("assets"))
    print(
        f"{stage} {summary['catalog']}: {total} items, {summary['processed']} computed, "
        f"{summary['skipped']} up to date, {len(summary['failed'])} failed "
        f"({summary['seconds']:.1f} s){extra}"
    )
    for failure in summary["failed"]:
        print(f"  FAILED {failure['shape_id']}: {failure['reason'].splitlines()[0][:300]}")


def cmd_canonicalize(args: argparse.Namespace) -> int:
    from flows.canonicalize import canonicalize_flow

    summary = _run_flow(canonicalize_flow, args)
    _print_counts("canonicalize", summary)
    if summary["round_trip_mean"] is not None:
        print(
            f"  round trip |Phi_0i(Phi_i0(x)) - x|: mean {summary['round_trip_mean']:.2e}, "
            f"max {summary['round_trip_max']:.2e}"
        )
    _write_summary(args, summary)
    return 0


def cmd_correspond(args: argparse.Namespace) -> int:
    from flows.correspond import correspond_flow

    summary = _run_flow(correspond_flow, args)
    _print_counts("correspond", summary, f"; templates {', '.join(summary['templates'])}")
    print(summary["sms_markdown"])
    _write_summary(args, summary)
    return 0


def cmd_assets(args: argparse.Namespace) -> int:
    from flows.assets import assets_flow

    summary = _run_flow(assets_flow, args)
    _print_counts("assets", summary)
    print(f"  library: {summary['folder']} (index {', '.join(summary['index'])})")
    _write_summary(args, summary)
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from flows.report import report_flow

    summary = _run_flow(report_flow, args, dask=False)
    print(f"report {summary['catalog']}: {summary['report']}" + ("" if summary["written"] else " (unchanged)"))
    return 0


def cmd_reconstruct(args: argparse.Namespace) -> int:
    from flows.reconstruct import reconstruct_flow

    summary = _run_flow(
        reconstruct_flow,
        args,
        input_dir=args.input,
        heldout=args.heldout,
        fine_tune=False if args.no_finetune else None,
        top_k=args.top_k,
        retrieval=args.retrieval,
        n_points=args.points,
        noise=args.noise,
        normalize=not args.no_normalize,
        force=args.force,
    )
    if summary.get("note"):
        print(f"reconstruct {summary['catalog']}: {summary['note']}")
    else:
        print(
            f"reconstruct {summary['catalog']}: {summary['observations']} observation(s) from {summary['input']}, "
            f"{len(summary['failed'])} failed ({summary['seconds']:.0f} s)"
        )
        for method, secs in summary.get("seconds_per_shape", {}).items():
            print(f"  {method}: {secs:.1f} s per shape")
        for method, row in summary.get("methods", {}).items():
            print(
                f"  {method}: Chamfer-L1 x10 {row['chamfer_l1_x10']:.4f}, IoU {row['iou']:.4f}, "
                f"NC {row['normal_consistency']:.4f}"
            )
        for failure in summary["failed"]:
            print(f"  FAILED {failure['file']}: {failure['reason']}")
    print(f"  meshes and metrics: {summary['folder']}")
    _write_summary(args, summary)
    return 0


def cmd_interpolate(args: argparse.Namespace) -> int:
    from flows.interpolate import DEFAULT_OUT, interpolate_flow
    from flows.runtime import prefect_api

    out = args.out
    if out is None and args.catalog:
        from pipeline.catalog import load_catalog

        out = str(load_catalog(args.catalog_file, args.catalog).paths["reports"] / "pose")
    with prefect_api():
        summary = interpolate_flow(
            meshes=args.meshes or None,
            out_dir=out or DEFAULT_OUT,
            variants=args.variants.split(",") if args.variants else None,
            steps=args.steps,
            vertices_per_step=args.vertices_per_step,
            edges_per_step=args.edges_per_step,
            max_seconds=args.max_seconds,
            frames_per_segment=args.frames,
            show_progress=not args.no_progress,
        )
    print(f"interpolate: {summary['key_frames']} ({summary['seconds']:.0f} s)")
    print(summary["table"])
    print(f"  frames, plot and table: {summary['folder']}")
    _write_summary(args, summary)
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from flows.pipeline import pipeline_flow
    from flows.runtime import prefect_api

    with prefect_api():
        run = pipeline_flow(
            catalog_name=args.catalog,
            catalog_file=args.catalog_file,
            stages=args.stages,
            preset=args.preset,
            steps=args.steps,
            retrain=args.retrain,
            dask_address=args.dask_address,
            workers=args.workers,
            fail_on_error=args.fail_on_error,
            show_progress=not args.no_progress,
        )
    printers = {
        "preprocess": _print_preprocess,
        "train": _print_train,
        "canonicalize": lambda s: _print_counts("canonicalize", s),
        "correspond": lambda s: (_print_counts("correspond", s), print(s["sms_markdown"])),
        "assets": lambda s: _print_counts("assets", s),
    }
    print()
    for stage, summary in run["summaries"].items():
        if stage in printers:
            printers[stage](summary)
    summaries = run["summaries"]
    print(
        f"\npipeline {args.catalog}: {len(run['stages'])} stage(s) in {run['seconds']:.0f} s; "
        f"stages that did work: {[s for s, w in run['did_work'].items() if w] or 'none'}"
    )
    if "assets" in summaries:
        print(f"  asset library: {summaries['assets']['folder']}")
    if "report" in summaries:
        print(f"  report: {summaries['report']['report']}")
    _write_summary(args, run)
    return 0


def cmd_status(args: argparse.Namespace) -> int:
    from flows.status import catalog_status, format_status

    print(format_status(catalog_status(args.catalog_file, args.catalog)))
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
    p.set_defaults(func=cmd_preprocess)

    p = sub.add_parser("train", help="train the hub-and-spoke deformation space (or embed new shapes)")
    _add_common(p, dask=False)
    p.add_argument("--preset", default=None, help="model preset: light (CPU default) or paper (GPU)")
    p.add_argument("--steps", type=int, default=None, help="training steps (overrides the catalog's)")
    p.add_argument("--retrain", action="store_true", help="train anew even if the model could be reused")
    p.set_defaults(func=cmd_train)

    for name, func, text in (
        ("canonicalize", cmd_canonicalize, "deform every shape to the hub (canonical coordinates)"),
        ("correspond", cmd_correspond, "dense correspondence maps, label transfer and the SMS table"),
        ("assets", cmd_assets, "deform templates into every target: the annotated asset library"),
    ):
        p = sub.add_parser(name, help=text)
        _add_common(p)
        p.set_defaults(func=func)

    p = sub.add_parser("report", help="write the HTML report of a catalog's outputs")
    _add_common(p, dask=False)
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("run", help="the whole pipeline: preprocess, train, canonicalize, correspond, assets, report")
    _add_common(p)
    p.add_argument("--stages", default="all", help="comma-separated subset of the stages (default: all)")
    p.add_argument("--preset", default=None, help="model preset: light (CPU default) or paper (GPU)")
    p.add_argument("--steps", type=int, default=None, help="training steps (overrides the catalog's)")
    p.add_argument("--retrain", action="store_true", help="train anew even if the model could be reused")
    p.add_argument("--fail-on-error", action="store_true", help="exit non-zero when any item failed")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("reconstruct", help="complete meshes from point clouds by retrieval + deformation")
    _add_common(p)
    p.add_argument("--input", default=None, help="folder of point clouds (PLY, XYZ, NPY) to reconstruct")
    p.add_argument("--heldout", default=None, help="a preprocessed catalog whose shapes give noisy inputs")
    p.add_argument("--no-finetune", action="store_true", help="deform with the trained network as it is")
    p.add_argument("--top-k", type=int, default=None, help="templates retrieved per observation (default 5)")
    p.add_argument(
        "--retrieval",
        choices=("latent", "fit"),
        default=None,
        help="latent: nearest in latent space (the paper, default); fit: every template deformed, best fits kept",
    )
    p.add_argument("--points", type=int, default=None, help="input points per held-out shape (default 300)")
    p.add_argument("--noise", type=float, default=None, help="noise std on held-out inputs (default 0.005)")
    p.add_argument("--no-normalize", action="store_true", help="input points are already in the unit cube")
    p.add_argument("--force", action="store_true", help="recompute even if the outputs are up to date")
    p.set_defaults(func=cmd_reconstruct)

    p = sub.add_parser("interpolate", help="pose interpolation between meshes of one connectivity")
    p.add_argument("meshes", nargs="*", help="two or more key-frame meshes (default: the built-in figure)")
    p.add_argument("--out", default=None, help="output folder (default data/05_reports/pose)")
    p.add_argument("--catalog", default=None, help="write into this catalog's reports/pose (its report shows it)")
    p.add_argument("--catalog-file", default="data_catalog.yaml", help="path of data_catalog.yaml")
    p.add_argument("--variants", default=None, help="comma-separated subset of the flow variants (default all)")
    p.add_argument("--steps", type=int, default=None, help="training steps per variant (paper: 1000)")
    p.add_argument("--vertices-per-step", type=int, default=None, help="vertices drawn per step (0: all)")
    p.add_argument("--edges-per-step", type=int, default=None, help="edges drawn per step (0: all)")
    p.add_argument("--max-seconds", type=float, default=None, help="wall-clock budget per variant")
    p.add_argument("--frames", type=int, default=21, help="frames per segment in the outputs")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_interpolate)

    p = sub.add_parser("status", help="per catalog: each stage's state, counts, failures and last run")
    p.add_argument("catalog", nargs="?", default=None, help="one catalog (default: every catalog)")
    p.add_argument("--catalog-file", default="data_catalog.yaml", help="path of data_catalog.yaml")
    p.set_defaults(func=cmd_status)

    for p in sub.choices.values():
        p.add_argument("--summary-json", default=None, help="also write the run summary to this JSON file")
    return parser


def _terminate(signum, frame) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def main(argv: list[str] | None = None) -> int:
    from pipeline.errors import ShapeFlowError

    args = build_parser().parse_args(argv)
    # SIGTERM (a scheduler, `kill`) unwinds like Ctrl-C, so that the Prefect server this command started,
    # its Dask cluster and the store lock are released instead of being left behind.
    signal.signal(signal.SIGTERM, _terminate)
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
