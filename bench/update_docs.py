"""Copy the recorded result tables (bench/results/*.md, experiments/results/*.md) into the documents.

README.md and docs/*.md hold blocks `<!-- bench/results/NAME.md -->` ... `<!-- /bench/results/NAME.md -->`
(or experiments/results/...); each is replaced by the current content of that file, which the bench and
experiment scripts write. A result file writes its links relative to the repository root; in a document
under docs/ they are rewritten relative to the document. Its headings go one level below the document's
section that holds the block. Run after any bench or experiment script:

    python bench/update_docs.py
"""

from __future__ import annotations

import os
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BLOCK = re.compile(r"(<!-- (?P<name>(?:bench|experiments)/results/[\w.-]+\.md) -->\n).*?(<!-- /(?P=name) -->)", re.S)
LINK = re.compile(r"\]\((?!https?:|#|/)([^)\s]+)\)")
HEADING = re.compile(r"^(#{1,6}) ", re.M)


def documents() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def relinked(text: str, document: Path) -> str:
    """`text`'s repository-relative links made relative to `document`'s folder."""
    if document.parent == ROOT:
        return text
    return LINK.sub(lambda m: f"]({os.path.relpath(ROOT / m[1], document.parent)})", text)


def nested(text: str, level: int) -> str:
    """`text`'s headings moved `level` levels down (a top-level heading of a result file under a level-2
    section becomes a level-3 one)."""
    return HEADING.sub(lambda m: "#" * min(6, len(m[1]) + level) + " ", text)


def filled(document: Path) -> tuple[str, int, list[str]]:
    """`document`'s text with every block replaced by its file, the number of blocks, the files missing."""
    text = document.read_text()
    missing: list[str] = []

    def one(match: re.Match) -> str:
        source = ROOT / match["name"]
        if not source.is_file():
            missing.append(match["name"])
            return match[0]
        above = HEADING.findall(BLOCK.sub("", text[: match.start()]))  # the document's own headings
        body = nested(relinked(source.read_text().rstrip(), document), len(above[-1]) if above else 0)
        return f"{match[1]}{body}\n{match[3]}"

    return BLOCK.sub(one, text), len(BLOCK.findall(text)), missing


def main() -> int:
    for document in documents():
        text, blocks, missing = filled(document)
        if text != document.read_text():
            document.write_text(text)
        for name in missing:
            print(f"{name} does not exist yet: run the script that writes it", file=sys.stderr)
        if blocks:
            print(f"{document.relative_to(ROOT)}: {blocks} result block(s), {len(missing)} missing")
    return 0


if __name__ == "__main__":
    sys.exit(main())
