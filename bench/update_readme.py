"""Copy the recorded benchmark tables (bench/results/*.md) into README.md.

README.md holds blocks `<!-- results/NAME.md -->` ... `<!-- /results/NAME.md -->`; each is replaced by the
current content of bench/results/NAME.md, which the bench scripts write. Run after any bench script:

    .venv/bin/python bench/update_readme.py
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BLOCK = re.compile(r"(<!-- results/(?P<name>[\w.-]+\.md) -->\n).*?(<!-- /results/(?P=name) -->)", re.S)


def main() -> int:
    readme = ROOT / "README.md"
    text = readme.read_text()
    missing = []

    def fill(match: re.Match) -> str:
        source = ROOT / "bench" / "results" / match["name"]
        if not source.is_file():
            missing.append(match["name"])
            return match[0]
        return f"{match[1]}{source.read_text().rstrip()}\n{match[3]}"

    updated = BLOCK.sub(fill, text)
    readme.write_text(updated)
    for name in missing:
        print(f"bench/results/{name} does not exist yet: run its bench script", file=sys.stderr)
    print(f"README.md: {len(BLOCK.findall(text))} result block(s), {len(missing)} missing")
    return 0


if __name__ == "__main__":
    sys.exit(main())
