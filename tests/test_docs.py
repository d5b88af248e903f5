"""The docs hold together: links resolve, every decision is indexed, and paths named in code exist.

docs/ARCHITECTURE.md is the map; the decisions are one file each under docs/decisions/, the on-disk
formats under docs/reference/. These checks read files only (no package is imported).
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
DECISIONS = DOCS / "decisions"
SKIP_DIRS = {".git", ".venv", "runs", "data", "node_modules", "__pycache__"}
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
DOC_PATH = re.compile(r"docs/[\w./-]+\.md")
DECISION_NUMBER = re.compile(r"docs/decisions/(\d{4})")


def markdown_files() -> list[Path]:
    return [ROOT / "README.md", *sorted(DOCS.rglob("*.md"))]


def source_files() -> list[Path]:
    out = []
    for p in ROOT.rglob("*"):
        if p.is_file() and p.suffix in {".py", ".md", ".toml", ".sh", ".cfg"} and not SKIP_DIRS & set(p.relative_to(ROOT).parts):
            out.append(p)
    return out


def decision_files() -> list[Path]:
    return sorted(p for p in DECISIONS.glob("[0-9][0-9][0-9][0-9]-*.md"))


@pytest.mark.parametrize("md", markdown_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(md: Path):
    broken = []
    for target in LINK.findall(md.read_text()):
        if re.match(r"[a-z]+:", target) or target.startswith("#"):
            continue
        path = (md.parent / target.split("#")[0]).resolve()
        if not path.exists():
            broken.append(target)
    assert not broken, f"{md.relative_to(ROOT)} links to missing files: {broken}"


def test_docs_paths_named_anywhere_exist():
    missing = set()
    for f in source_files():
        text = f.read_text(errors="replace")
        for path in DOC_PATH.findall(text):
            if "NNNN" not in path and not (ROOT / path).exists():  # NNNN: the template's name
                missing.add(f"{f.relative_to(ROOT)}: {path}")
        for number in DECISION_NUMBER.findall(text):
            if not list(DECISIONS.glob(f"{number}-*.md")):
                missing.add(f"{f.relative_to(ROOT)}: docs/decisions/{number}")
    assert not missing, "docs paths that do not exist:\n" + "\n".join(sorted(missing))


def test_decisions_are_numbered_once_and_in_order():
    numbers = [int(p.name[:4]) for p in decision_files()]
    assert numbers, "no decision files"
    assert numbers == list(range(1, len(numbers) + 1)), numbers


@pytest.mark.parametrize("decision", decision_files(), ids=lambda p: p.name)
def test_each_decision_is_indexed_and_has_its_parts(decision: Path):
    text = decision.read_text()
    assert text.startswith(f"# {decision.name[:4]}. "), "the title reads '# NNNN. Title'"
    for part in ("\nStatus:", "\nWhere:", "\n## Context", "\n## Decision"):
        assert part in text, f"{decision.name} lacks {part.strip()!r}"
    assert f"(decisions/{decision.name})" in (DOCS / "ARCHITECTURE.md").read_text(), \
        f"{decision.name} is not in docs/ARCHITECTURE.md's index"
