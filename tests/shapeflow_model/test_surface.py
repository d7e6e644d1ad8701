"""The library's public surface: `shapeflow_model.PUBLIC`, listed once, every name there and cheap to import;
pipeline/ and flows/ take nothing from under it."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import shapeflow_model

ROOT = Path(__file__).resolve().parents[2]


def test_every_public_name_is_listed_once_and_resolves():
    names = [name for names in shapeflow_model.PUBLIC.values() for name in names]
    assert len(names) == len(set(names)) and sorted(names) == shapeflow_model.__all__
    for name in [*names, *shapeflow_model.MODULES]:
        assert getattr(shapeflow_model, name) is not None, name
    assert set(dir(shapeflow_model)) >= set(names)


def test_importing_the_library_and_its_errors_loads_no_torch():
    code = "import sys, shapeflow_model\nfrom shapeflow_model import ConfigError\nprint('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "False"


def test_pipeline_and_flows_import_only_the_public_surface():
    allowed = {"shapeflow_model", *(f"shapeflow_model.{m}" for m in shapeflow_model.MODULES)}
    offenders = []
    for package in ("pipeline", "flows"):
        for path in sorted((ROOT / package).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text())):
                modules = [node.module] if isinstance(node, ast.ImportFrom) and node.level == 0 else []
                modules += [a.name for a in node.names] if isinstance(node, ast.Import) else []
                for module in modules:
                    if module and module.startswith("shapeflow_model") and module not in allowed:
                        offenders.append(f"{path.relative_to(ROOT)}:{node.lineno}: {module}")
    assert not offenders
