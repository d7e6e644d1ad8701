"""The layering of the code base: pipeline/ imports no Prefect or Dask, shapeflow_model/ imports neither
pipeline/ nor flows/. (The line budgets that stood here are retired: code is written as `ruff format`
writes it, and thin files are a matter of review, not of packing lines.)"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize(
    ("package", "forbidden"),
    [
        ("pipeline", {"prefect", "prefect_dask", "dask", "distributed", "flows"}),
        ("shapeflow_model", {"pipeline", "flows"}),
    ],
)
def test_packages_import_only_what_their_layer_may(package, forbidden):
    offenders = {
        str(path.relative_to(ROOT)): sorted(imported_modules(path) & forbidden)
        for path in sorted((ROOT / package).rglob("*.py"))
        if imported_modules(path) & forbidden
    }
    assert not offenders


def test_importing_every_pipeline_module_loads_no_prefect_or_dask():
    modules = sorted(
        ".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
        for p in (ROOT / "pipeline").rglob("*.py")
    )
    code = (
        f"import importlib, sys\nfor m in {modules!r}: importlib.import_module(m)\n"
        "print(sorted({m.split('.')[0] for m in sys.modules} & {'prefect', 'dask', 'distributed', 'flows'}))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "[]"
