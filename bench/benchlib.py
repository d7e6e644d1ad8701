"""What the end-to-end benchmarks share: one catalog entry run through the CLI on a fresh data root, and the
table they write. (A sibling of the scripts: `python bench/NAME.py` finds it on its own folder's path.)"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import yaml

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"


def catalog_file(folder: Path, name: str, entry: dict[str, Any]) -> Path:
    """A catalog file in `folder` holding only `name` (data_catalog.yaml's layout, its data root `folder/data`)."""
    document = yaml.safe_load((ROOT / "data_catalog.yaml").read_text())
    path = folder / "data_catalog.yaml"
    catalog = {"data_root": "data", "layout": document.get("layout", {}), "catalogs": {name: entry}}
    path.write_text(yaml.safe_dump(catalog))
    return path


def catalog_entry(name: str) -> dict[str, Any]:
    """The entry `name` of the repository's data_catalog.yaml."""
    return yaml.safe_load((ROOT / "data_catalog.yaml").read_text())["catalogs"][name]


def run_catalog(catalog: Path, name: str, summary: Path, *extra: str) -> tuple[dict, float]:
    """`shapeflow run NAME` on `catalog` (no progress bars): its summary and its wall seconds."""
    command = [str(Path(sys.executable).with_name("shapeflow")), "run", name, "--catalog-file", str(catalog)]
    started = time.perf_counter()
    subprocess.run([*command, "--no-progress", "--summary-json", str(summary), *extra], check=True)
    return json.loads(summary.read_text()), time.perf_counter() - started


def write_table(path: Path, lines: list[str]) -> None:
    """The result file (a Markdown page, `python bench/update_docs.py` copies it into the documents)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
