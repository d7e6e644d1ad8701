"""The report at catalog sizes: report.html and the data files beside it for a synthetic asset library of
40, 400 and 4,000 shapes (top_k 3: 3 assets a shape, and every shape beside a template), written by
`pipeline.report.write_report` and opened from file:// by headless Chromium (tests/pipeline/browser.py).

    .venv/bin/python bench/bench_report.py [--shapes 40 400 4000] [--subdivisions 3]

The library is `pipeline.report.synthetic.synthetic_library` (icospheres of 642 vertices at subdivisions 3,
about the size of a preprocessed chair's mesh on the page; no store, no model): what is measured is the page
and its data, not the reading of the store. For each size: the seconds to render and write, report.html's
size, the data files' total size and count, the browser's seconds from navigation until the first view is
drawn and the first table page shown, until an asset of the table's last page is shown on demand, and to
sort the whole table by a column (every page of rows read).
Writes bench/results/report.md.
"""

from __future__ import annotations

import argparse
import datetime as dt
import importlib.util
import os
import platform
import resource
import tempfile
import time
from pathlib import Path

from pipeline.report import report_files, write_report
from pipeline.report.synthetic import synthetic_library

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results" / "report.md"


def _browser_driver():
    """tests/pipeline/browser.py, the tests' own Chromium driver (read by its path: tests/ is no package)."""
    spec = importlib.util.spec_from_file_location("report_browser", ROOT / "tests" / "pipeline" / "browser.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


browser_driver = _browser_driver()
open_page, page_problems, start_browser = (
    browser_driver.open_page,
    browser_driver.page_problems,
    browser_driver.start_browser,
)
TOP_K = 3


def machine() -> str:
    names = [ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines() if "model name" in ln]
    mem = int(Path("/proc/meminfo").read_text().split()[1]) / 2**20
    cpu = names[0] if names else platform.processor() or platform.machine()
    return f"{cpu}, {os.cpu_count()} logical cores, {mem:.0f} GiB, load average {os.getloadavg()[0]:.1f}"


def open_in_browser(browser, page: Path) -> dict[str, float]:
    """Seconds from navigation to the first view drawn and the first table page shown; then to one asset
    of the table's last page shown (its page of rows, its view page and its mesh bundles loaded then)."""
    started = time.perf_counter()
    session, start = open_page(browser, page)
    browser.wait_for(session, "window.viewerReady === true", timeout=300)
    browser.evaluate(session, "window.reportTable.ready")
    opened = time.perf_counter() - started
    at_open = len(browser.evaluate(session, "ShapeFlowData.loaded()"))
    started = time.perf_counter()
    browser.evaluate(session, "window.reportTable.show(window.reportTable.pages() - 1)")
    browser.evaluate(session, "document.querySelector('#asset-table tbody tr:last-child button.view-asset').click()")
    browser.wait_for(session, "window.reportViewer.current() > 0", timeout=300)
    on_demand = time.perf_counter() - started
    started = time.perf_counter()
    browser.evaluate(session, "window.reportTable.sort(3)")  # every page of rows read, sorted, the first drawn
    sorted_s = time.perf_counter() - started
    errors, remote = page_problems(browser, session, start)
    if errors or remote or browser.evaluate(session, "window.reportErrors"):
        raise RuntimeError(f"{page}: the page reported problems: {errors} {remote}")
    return {"open_s": opened, "files_at_open": at_open, "asset_s": on_demand, "sort_s": sorted_s}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shapes", type=int, nargs="+", default=[40, 400, 4000])
    parser.add_argument("--subdivisions", type=int, default=3)
    args = parser.parse_args()
    rows = []
    browsers = start_browser()
    browser = next(browsers)
    try:
        with tempfile.TemporaryDirectory(prefix="bench-report-") as tmp:
            warm = write_report(Path(tmp) / "warm" / "report.html", synthetic_library(4, top_k=1, subdivisions=1))
            open_in_browser(browser, warm)  # the browser's own start-up is not the page's
            for n in args.shapes:
                data = synthetic_library(n, top_k=TOP_K, subdivisions=args.subdivisions)
                started = time.perf_counter()
                page = write_report(Path(tmp) / f"n{n}" / "report.html", data)
                written = time.perf_counter() - started
                del data
                files = report_files(page)
                sizes = [f.stat().st_size for f in files[1:]]
                row = {"shapes": n, "assets": n * TOP_K, "write_s": written, "page": page.stat().st_size}
                row.update(data_bytes=sum(sizes), n_files=len(sizes), largest=max(sizes))
                row.update(open_in_browser(browser, page))
                rows.append(row)
                print(row, flush=True)
    finally:
        browsers.close()
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**10
    mb = lambda b: f"{b / 1e6:.2f}"  # noqa: E731
    lines = [
        "# The report at catalog sizes",
        "",
        f"`python bench/bench_report.py --shapes {' '.join(map(str, args.shapes))} --subdivisions "
        f"{args.subdivisions}`, {dt.date.today()}; machine: {machine()}; headless Chromium (swiftshader WebGL, "
        f"no GPU) from tests/pipeline/browser.py. A synthetic library (`pipeline.report.synthetic`: meshes of "
        f"{10 * 4**args.subdivisions + 2} vertices, {TOP_K} assets a shape, every shape beside a template, a "
        "latent code a shape), not read from a store. report.html holds the summary, metrics and charts (the "
        "latent scatter, the one part that grows with the catalog, draws at most 5,000 shapes, "
        "`ReportLimits.max_scatter_points`); the asset table's rows and the "
        "viewer's meshes and views are files in `report_data/` beside it, loaded when a page or a view is shown. "
        "Times in the browser are to the nearest 0.2 s (the poll of `wait_for`).",
        "",
        "| shapes | assets | report.html (MB) | data beside it (MB) | data files | largest file (MB) | write (s) "
        "| open: first view and table page (s) | files read to open | an asset of the last table page (s) "
        "| sort every row (s) |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['shapes']:,} | {r['assets']:,} | {mb(r['page'])} | {mb(r['data_bytes'])} | {r['n_files']:,} | "
            f"{mb(r['largest'])} | {r['write_s']:.1f} | {r['open_s']:.2f} | {r['files_at_open']} | "
            f"{r['asset_s']:.2f} | {r['sort_s']:.2f} |"
        )
    lines += [
        "",
        f"Peak memory of the writing process: {peak:.0f} MB (the whole library's arrays and text are held at once).",
    ]
    RESULTS.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
