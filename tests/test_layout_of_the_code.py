"""The layering of the code base: pipeline/ imports no Prefect or Dask, shapeflow_model/ imports neither
pipeline/ nor flows/. (The line budgets that stood here are retired: code is written as `ruff format`
writes it, and thin files are a matter of review, not of packing lines.)"""

from __future__ import annotations

import ast
import re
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


# ------------------------------------------------------------------------------------------ the documents
README = ROOT / "README.md"
DOCUMENTS = [README, *sorted((ROOT / "docs").glob("*.md"))]
#: a path to a document or a result file, as the source and the documents name them
NAMED = re.compile(r"(?<![\w/.-])((?:docs|bench/results|experiments/results)/[\w./-]*[\w-]\.(?:md|png|jsonl))")
PLACEHOLDERS = ("NAME", "TARGET")  # bench/results/demo_TARGET.md: one file per engine target
LINK = re.compile(r"\]\((?!https?:|#|mailto:)([^)\s#]+)")


def sources() -> list[Path]:
    folders = ("pipeline", "flows", "shapeflow_model", "bench", "experiments", "scripts", "tests")
    files = [p for folder in folders for p in (ROOT / folder).rglob("*") if p.suffix in {".py", ".sh", ".c"}]
    return [*files, *DOCUMENTS, ROOT / "pyproject.toml", ROOT / "data_catalog.yaml"]


def test_the_readme_is_a_users_guide_of_about_400_lines_at_most():
    assert len(README.read_text().splitlines()) <= 420


def test_every_document_the_source_or_the_documents_name_is_in_the_repository():
    named = {
        (str(path.relative_to(ROOT)), name)
        for path in sources()
        for name in NAMED.findall(path.read_text(errors="replace"))
        if not any(p in name for p in PLACEHOLDERS)
    }
    assert named, "the pattern finds nothing: it no longer matches how documents are named"
    assert sorted((where, name) for where, name in named if not (ROOT / name).exists()) == []
    linked = {(doc.name, link) for doc in DOCUMENTS for link in LINK.findall(doc.read_text())}
    missing = [
        (doc, link)
        for doc, link in linked
        if not ((README.parent if doc == "README.md" else ROOT / "docs") / link).exists()
    ]
    assert missing == []


CODE_PATH = re.compile(r"(?<![\w/.-])((?:pipeline|flows|shapeflow_model|tests|bench|experiments|scripts)/[\w./-]*\w)")


def test_every_file_or_folder_the_user_documents_name_is_there():
    """README.md and docs/ (but ARCHITECTURE.md, whose example stage is made up) name code as it is laid out."""
    guides = [doc for doc in DOCUMENTS if doc.name != "ARCHITECTURE.md"]
    named = {(doc.name, name) for doc in guides for name in CODE_PATH.findall(doc.read_text())}
    gone = [
        (doc, name) for doc, name in named if not any(p in name for p in PLACEHOLDERS) and not (ROOT / name).exists()
    ]
    assert sorted(gone) == []


def test_no_document_points_outside_the_repository():
    outside = re.compile(r"\.\./shared|/work/shared|\.\./paper/")
    here = Path(__file__).resolve()
    hits = [str(p.relative_to(ROOT)) for p in sources() if p != here and outside.search(p.read_text(errors="replace"))]
    assert hits == []


def test_the_documents_hold_the_current_result_tables():
    """bench/update_docs.py has nothing left to copy: every block holds its result file as it is now."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("update_docs", ROOT / "bench" / "update_docs.py")
    update_docs = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(update_docs)
    stale = []
    for document in update_docs.documents():
        text, _, missing = update_docs.filled(document)
        assert missing == [], f"{document.name} names result files that do not exist"
        if text != document.read_text():
            stale.append(document.name)
    assert stale == [], "run `python bench/update_docs.py`"


def test_bench_and_experiments_edit_no_import_path_and_cache_nothing_in_the_temporary_folder():
    scripts = [*(ROOT / "bench").glob("*.py"), *(ROOT / "experiments").glob("*.py")]
    assert [p.name for p in scripts if "sys.path.insert" in p.read_text()] == []
    experiments = [p for p in scripts if p.parent.name == "experiments"]
    assert [p.name for p in experiments if re.search(r"\btempfile\b|/tmp\b", p.read_text())] == []
