"""The `shapeflow` command: one subcommand per stage of the registry, plus the whole pipeline, pose
interpolation and the status.

Every subcommand checks its catalog (every section) and options first (argparse refuses an unknown stage,
preset or variant and a worker count below 1 with the valid values listed); a command that writes the store
then takes its writer lock (refused while another writer holds it, or queued with --wait), gets a Prefect
API (the user's, or a loopback server of its own for the duration of the command, its database under the
data root) and, for Dask stages, a Dask cluster that starts when a stage first has work (a LocalCluster,
or --dask-address). Readers (status, verify) take no lock. Every error is one line naming the file and the
reason.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import signal
import sys
from collections.abc import Iterator
from pathlib import Path

from flows.environment import apply_quiet_env
from flows.interrupts import INTERRUPTED, interrupted, quiet, terminate

# The command prints its own summaries and clean errors; Prefect's console tracebacks would bury them
# (the Prefect API still stores every log). Set before Prefect is imported anywhere below.
os.environ.setdefault("PREFECT_LOGGING_HANDLERS_CONSOLE_LEVEL", "CRITICAL")
apply_quiet_env()


def stage_list(text: str) -> str:
    """argparse type: `all` or a comma-separated subset of the pipeline's stages."""
    from flows.registry import parse_stages
    from pipeline.errors import CatalogError

    try:
        parse_stages(text)
    except CatalogError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def version() -> str:
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as package_version

    try:
        return package_version("shapeflow-pipeline")
    except PackageNotFoundError:
        return "unknown (not installed)"


class _VersionAction(argparse.Action):
    """`--version`: the package's version and which CPU engine this machine runs (built only when asked)."""

    def __init__(self, option_strings, dest, help=None):
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        from shapeflow_model import fused

        print(f"shapeflow {version()}\n{fused.describe()}")
        parser.exit()


def _add_common(parser: argparse.ArgumentParser, dask: bool = True) -> None:
    from pipeline.stages.registry import at_least

    parser.add_argument("catalog", help="catalog name in the catalog file (the built-in one is `demo`)")
    parser.add_argument("--catalog-file", default="data_catalog.yaml", help="path of data_catalog.yaml")
    if dask:
        parser.add_argument(
            "--dask-address",
            default=None,
            help="address of an existing Dask scheduler (tcp://host:8786); default: a LocalCluster on this machine",
        )
        parser.add_argument("--workers", type=at_least(1), default=2, help="LocalCluster worker processes (>= 1)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--wait", action="store_true", help="queue behind a command writing the same store")


def _prefect_home(catalog) -> Path:
    """The catalog's PREFECT_HOME for the server this command may start, set before Prefect is imported (which
    creates its home): nothing of this command touches the user's ~/.prefect. A server of the user's keeps it."""
    home = catalog.layout.prefect_home
    if not os.environ.get("PREFECT_API_URL"):
        with contextlib.suppress(OSError):  # a read-only data root: the store lock says so, in one line
            home.mkdir(parents=True, exist_ok=True)
        os.environ["PREFECT_HOME"] = str(home)
    return home


@contextlib.contextmanager
def _writer(args: argparse.Namespace, catalog) -> Iterator[None]:
    """The store's writer lock for this command (refused, or with --wait queued, while another holds it)."""
    from pipeline import store
    from pipeline.files import remove_temporaries
    from pipeline.lock import StoreLock

    def waiting(message: str) -> None:
        print(f"shapeflow {args.command}: {message}", file=sys.stderr, flush=True)

    owner = f"shapeflow {args.command} {catalog.name}"
    with StoreLock(catalog.store_path, owner=owner, wait=getattr(args, "wait", False), on_wait=waiting):
        store.clean_temporaries(catalog.store_path)  # what a killed command left: no writer runs now
        remove_temporaries(catalog.layout.assets, catalog.layout.reports)
        yield


def _write_summary(args: argparse.Namespace, summary: dict | list) -> None:
    if getattr(args, "summary_json", None):
        Path(args.summary_json).write_text(json.dumps(summary, indent=2, default=str))


def _reported(record: logging.LogRecord) -> bool:
    """Console filter: False for the log of an exception this command reports itself in one line (ours, an
    interrupt, a full disk), which Prefect would print with its traceback (the API still stores it)."""
    from pipeline import diskspace
    from pipeline.errors import ShapeFlowError

    exc = record.exc_info[1] if record.exc_info else sys.exc_info()[1]  # or the one being handled
    if interrupted(exc):  # Prefect's TerminationSignal on SIGTERM: quiet from now on
        INTERRUPTED.append(0)
        quiet()
        return False
    ours = isinstance(exc, ShapeFlowError | KeyboardInterrupt) or diskspace.disk_full(exc) is not None
    home = os.environ.get("PREFECT_HOME")
    full = exc is not None and home and diskspace.free_bytes(home) < diskspace.PREFECT_SERVER_BYTES
    return not (ours or full)


def _quiet_console() -> None:
    """Put `_reported` on Prefect's console handlers (call it with PREFECT_HOME set: it imports Prefect)."""
    from prefect.logging.handlers import PrefectConsoleHandler

    loggers = [logging.getLogger(), *(v for v in logging.Logger.manager.loggerDict.values() if hasattr(v, "handlers"))]
    for handler in {h for logger in loggers for h in logger.handlers if isinstance(h, PrefectConsoleHandler)}:
        handler.addFilter(_reported)


def _announced(args: argparse.Namespace):
    """flows.observe, its lines (stage started / finished, progress: stderr) prefixed `shapeflow <command>`
    (import it after `_prefect_home`: it imports Prefect)."""
    from flows import observe

    observe.announce_as(f"shapeflow {args.command}")
    return observe


def cmd_stage(args: argparse.Namespace) -> int:
    """One declared stage on one catalog (or, for a stage that needs none, on the one --catalog names)."""
    from flows.cluster import dask_cluster, dask_task_runner
    from flows.registry import by_name, describe, flow_parameters, load_catalog, load_flow, prepare
    from flows.runtime import prefect_api

    stage = by_name()[args.command]
    options = {option.param: getattr(args, option.param) for option in stage.options}
    if not stage.catalog:  # no store written: no lock, no Dask; the user's Prefect API or a server of its own
        catalog = load_catalog(args.catalog_file, args.catalog) if args.catalog else None
        params = prepare(stage, catalog, options)
        with prefect_api():
            summary = load_flow(stage)(**flow_parameters(stage, None, args.catalog_file, not args.no_progress, params))
        print(describe(stage, summary))
        _write_summary(args, summary)
        return 0
    catalog = load_catalog(args.catalog_file, args.catalog)
    home = _prefect_home(catalog)
    _quiet_console()
    params = prepare(stage, catalog, options)  # checked and resolved once, before any server starts
    run_flow = load_flow(stage)
    dask = (getattr(args, "dask_address", None), getattr(args, "workers", 1))
    with _writer(args, catalog), prefect_api(home), dask_cluster(*dask) as cluster:
        if stage.dask:
            run_flow = run_flow.with_options(task_runner=dask_task_runner(cluster))
        began = _announced(args).stage_started(stage.name, catalog.name)
        summary = run_flow(**flow_parameters(stage, args.catalog, args.catalog_file, not args.no_progress, params))
        _announced(args).stage_finished(stage.name, catalog.name, began, describe(stage, summary))
    print(describe(stage, summary))
    _write_summary(args, summary)
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from flows.pipeline import pipeline_flow
    from flows.registry import RUN_OPTIONS, by_name, describe, load_catalog, parse_stages, prepare, run_options
    from flows.runtime import prefect_api

    catalog = load_catalog(args.catalog_file, args.catalog)
    home = _prefect_home(catalog)
    _quiet_console()
    given = {option.param: getattr(args, option.param) for option in RUN_OPTIONS}
    declared = by_name()
    # each stage's parameters checked and resolved once, before any server starts; the flow runs with them
    prepared = {
        name: prepare(declared[name], catalog, run_options(declared[name], given)) for name in parse_stages(args.stages)
    }
    _announced(args)
    with _writer(args, catalog), prefect_api(home):
        run = pipeline_flow(
            catalog_name=args.catalog,
            catalog_file=args.catalog_file,
            show_progress=not args.no_progress,
            queue=False,  # a busy catalog is refused at its store's lock, naming the run that holds it
            stages=args.stages,
            dask_address=args.dask_address,
            workers=args.workers,
            prepared=prepared,
            **given,
        )
    print()
    for name, summary in run["summaries"].items():
        print(describe(declared[name], summary))
    worked = [s for s, w in run["did_work"].items() if w] or "none"
    print(f"\npipeline {args.catalog}: {len(run['stages'])} stage(s) in {run['seconds']:.0f} s; did work: {worked}")
    _write_summary(args, run)
    return 0


def cmd_verify(args: argparse.Namespace) -> int:
    from flows.registry import load_catalog
    from pipeline.verify import describe, repair_catalog, verify_catalog

    catalog = load_catalog(args.catalog_file, args.catalog)
    found = verify_catalog(catalog)  # a reader: no lock
    if args.repair and not found.ok:
        with _writer(args, catalog):
            found = verify_catalog(catalog)  # again under the lock: a writer may have finished meanwhile
            repair_catalog(catalog, found)
    print(describe(found))
    _write_summary(args, found.to_dict())
    return 0 if found.ok or (args.repair and found.model is None) else 1


def cmd_status(args: argparse.Namespace) -> int:
    from flows.status import catalog_status, format_status

    entries = catalog_status(args.catalog_file, args.catalog)
    print(json.dumps(entries, indent=2, default=str) if args.json else format_status(entries))
    _write_summary(args, entries)
    return 0


def _add_option(parser: argparse.ArgumentParser, option) -> None:
    """A declared option: a flag sets its flow parameter; a positional argument is named by it."""
    if option.flags[0].startswith("-"):
        parser.add_argument(*option.flags, dest=option.param, **option.args)
    else:
        parser.add_argument(option.param, **option.args)


def build_parser() -> argparse.ArgumentParser:
    from flows.registry import RUN_OPTIONS, pipeline_stages, stages

    parser = argparse.ArgumentParser(
        prog="shapeflow",
        description="ShapeFlow pipeline: learnable deformation spaces among 3D shapes, on Prefect + Dask.",
    )
    parser.add_argument("--version", action=_VersionAction, help="the version, and the CPU engine of this machine")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for stage in stages():
        p = sub.add_parser(stage.name, help=stage.help)
        if stage.catalog:
            _add_common(p, dask=stage.dask)
        else:
            p.add_argument("--catalog", default=None, help="write into this catalog's reports (its report shows them)")
            p.add_argument("--catalog-file", default="data_catalog.yaml", help="path of data_catalog.yaml")
            p.add_argument("--no-progress", action="store_true", help="no progress bar")
        for option in stage.options:
            _add_option(p, option)
        p.set_defaults(func=cmd_stage)

    names = pipeline_stages()
    p = sub.add_parser("run", help=f"the whole pipeline: {', '.join(names)}")
    _add_common(p)
    p.add_argument(
        "--stages",
        default="all",
        type=stage_list,
        help=f"comma-separated subset of the stages {', '.join(names)} (default: all)",
    )
    for option in RUN_OPTIONS:
        _add_option(p, option)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("verify", help="check every record of a catalog's store and its model against their checksums")
    p.add_argument("catalog", help="catalog name in the catalog file")
    p.add_argument("--catalog-file", default="data_catalog.yaml", help="path of data_catalog.yaml")
    p.add_argument("--repair", action="store_true", help="remove damaged records: the next run recomputes them")
    p.add_argument("--wait", action="store_true", help="with --repair: queue behind a command writing the store")
    p.set_defaults(func=cmd_verify)

    p = sub.add_parser("status", help="per catalog: each stage's state, counts, failures and last run")
    p.add_argument("catalog", nargs="?", default=None, help="one catalog (default: every catalog)")
    p.add_argument("--catalog-file", default="data_catalog.yaml", help="path of data_catalog.yaml")
    p.add_argument("--json", action="store_true", help="print the status as JSON")
    p.set_defaults(func=cmd_status)

    for p in sub.choices.values():
        p.add_argument("--summary-json", default=None, help="also write the run summary to this JSON file")
    return parser


def disk_full(args: argparse.Namespace, exc: BaseException):
    """A DiskFullError naming the stage for a full disk anywhere under `exc`: a write of ours (ENOSPC), or
    the Prefect server refusing a write because its database's disk is full (its log says so); else None."""
    from flows.pipeline import RUNNING
    from pipeline import diskspace
    from pipeline.errors import DiskFullError

    if isinstance(exc, DiskFullError):
        return exc
    stage = RUNNING.get("stage", args.command) if args.command == "run" else args.command
    if (error := diskspace.disk_full(exc)) is not None:
        path = error.filename or os.getcwd()
        return DiskFullError(stage, path, diskspace.free_bytes(path))
    home = Path(os.environ.get("PREFECT_HOME", ""))
    log = home / "server.log"
    with contextlib.suppress(OSError):
        database, need = home / "prefect.db", diskspace.PREFECT_SERVER_BYTES
        free = diskspace.free_bytes(database)
        if free < need and "database or disk is full" in log.read_text(errors="replace")[-100_000:]:
            return DiskFullError(f"{stage} (the Prefect database)", database, free, need)
    return None


def main(argv: list[str] | None = None) -> int:
    from pipeline.errors import ShapeFlowError

    args = build_parser().parse_args(argv)
    INTERRUPTED.clear()
    # SIGTERM (a scheduler, `kill`) unwinds like Ctrl-C, so that the Prefect server this command started,
    # its Dask cluster and the store lock are released instead of being left behind.
    signal.signal(signal.SIGTERM, terminate)
    signal.signal(signal.SIGINT, terminate)
    logging.raiseExceptions = False  # a log the Prefect API refuses (its disk full) is no traceback on stderr
    try:
        code = args.func(args)
    except Exception as exc:
        if interrupted(exc):
            return _interrupted_message(args)
        if (full := disk_full(args, exc)) is not None:
            exc = full
        elif not isinstance(exc, ShapeFlowError | OSError):
            raise
        # an OSError names its file: "[Errno 13] Permission denied: '...'"
        print(f"shapeflow {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return _interrupted_message(args)
    # a signal that something on the way swallowed still ends the command as interrupted, never as done
    return _interrupted_message(args) if INTERRUPTED else code


def _interrupted_message(args: argparse.Namespace) -> int:
    print(f"shapeflow {args.command}: interrupted; rerun the same command to resume", file=sys.stderr)
    return 130


if __name__ == "__main__":
    sys.exit(main())
