"""Citations of the design notes (`docs/data-contract.md §3.2`) point at sections that exist, and
the docs cite nothing outside the repository."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CITATION_RE = re.compile(r"docs/([A-Za-z0-9_-]+\.md)((?:\s*§\s*\d+(?:\.\d+)*(?:\s*,\s*§?\s*\d+(?:\.\d+)*)*)?)")
HEADING_RE = re.compile(r"^#{2,4} (\d+(?:\.\d+)*)\.? ", re.MULTILINE)
CITED_FILES = ("*.py", "*.md", "*.toml", "*.sh")


def sections(doc: Path) -> set[str]:
    return set(HEADING_RE.findall(doc.read_text()))


def citations(text: str) -> list[tuple[str, list[str]]]:
    """(file, [section numbers]) for each `docs/<file>.md §N[, §M]` in `text`."""
    return [(m.group(1), re.findall(r"\d+(?:\.\d+)*", m.group(2))) for m in CITATION_RE.finditer(text)]


def repo_files() -> list[Path]:
    skip = {".git", ".venv", "__pycache__", "runs", "data", "out", "build"}
    return [p for pattern in CITED_FILES for p in ROOT.rglob(pattern)
            if not skip & set(p.relative_to(ROOT).parts)]


def test_citation_parser():
    text = "see docs/data-contract.md §3.2, §4 and docs/model.md §6; docs/README.md"
    assert citations(text) == [("data-contract.md", ["3.2", "4"]), ("model.md", ["6"]), ("README.md", [])]


def test_every_cited_docs_section_exists():
    bad = []
    for path in repo_files():
        for doc, numbers in citations(path.read_text(errors="replace")):
            target = ROOT / "docs" / doc
            if not target.is_file():
                bad.append(f"{path.relative_to(ROOT)}: docs/{doc} does not exist")
                continue
            bad += [f"{path.relative_to(ROOT)}: docs/{doc} has no section {n}" for n in numbers
                    if n not in sections(target)]
    assert bad == []


def test_docs_sections_are_numbered_and_cite_nothing_outside_the_repo():
    for doc in sorted((ROOT / "docs").glob("*.md")):
        text = doc.read_text()
        if doc.name != "README.md":
            top = re.findall(r"^## (.*)$", text, re.MULTILINE)
            assert top and all(re.match(r"\d+\. ", t) for t in top), f"{doc.name}: unnumbered section"
        assert "DESIGN" not in text and "../shared" not in text and not re.search(r"\bissue \d", text), doc.name
