"""Citations of the design notes (`docs/data-contract.md §3.2`) point at sections that exist, and
the docs cite nothing outside the repository."""

from __future__ import annotations

import re
from pathlib import Path

from support import REPO

ROOT = REPO
CITATION_RE = re.compile(
    r"docs/([A-Za-z0-9_-]+\.md)((?:\s*§\s*\d+(?:\.\d+)*(?:\s*,\s*§?\s*\d+(?:\.\d+)*)*)?)"
)
HEADING_RE = re.compile(r"^#{2,4} (\d+(?:\.\d+)*)\.? ", re.MULTILINE)
CITED_FILES = ("*.py", "*.md", "*.toml", "*.sh")


def sections(doc: Path) -> set[str]:
    return set(HEADING_RE.findall(doc.read_text()))


def citations(text: str) -> list[tuple[str, list[str]]]:
    """(file, [section numbers]) for each `docs/<file>.md §N[, §M]` in `text`."""
    return [
        (m.group(1), re.findall(r"\d+(?:\.\d+)*", m.group(2))) for m in CITATION_RE.finditer(text)
    ]


def repo_files() -> list[Path]:
    skip = {".git", ".venv", "__pycache__", "runs", "data", "out", "build"}
    return [
        p
        for pattern in CITED_FILES
        for p in ROOT.rglob(pattern)
        if not skip & set(p.relative_to(ROOT).parts)
    ]


def test_citation_parser():
    text = "see docs/data-contract.md §3.2, §4 and docs/model.md §6; docs/README.md"
    assert citations(text) == [
        ("data-contract.md", ["3.2", "4"]),
        ("model.md", ["6"]),
        ("README.md", []),
    ]


def test_every_cited_docs_section_exists():
    bad = []
    for path in repo_files():
        for doc, numbers in citations(path.read_text(errors="replace")):
            target = ROOT / "docs" / doc
            if not target.is_file():
                bad.append(f"{path.relative_to(ROOT)}: docs/{doc} does not exist")
                continue
            bad += [
                f"{path.relative_to(ROOT)}: docs/{doc} has no section {n}"
                for n in numbers
                if n not in sections(target)
            ]
    assert bad == []


def test_docs_sections_are_numbered_and_cite_nothing_outside_the_repo():
    for doc in sorted((ROOT / "docs").glob("*.md")):
        text = doc.read_text()
        if doc.name != "README.md":
            top = re.findall(r"^## (.*)$", text, re.MULTILINE)
            assert top and all(re.match(r"\d+\. ", t) for t in top), (
                f"{doc.name}: unnumbered section"
            )
        assert (
            "DESIGN" not in text and "../shared" not in text and not re.search(r"\bissue \d", text)
        ), doc.name


# Outside-the-repo citations: `DESIGN §N` (a design file no clone has) or an issue number.
OUTSIDE_CITATION_RE = re.compile(r"DESIGN §|\b[Ii]ssue #?\d")
# Files allowed to carry such a citation: none. An entry (a path, or a prefix ending in '*') is a
# debt, to be paid by citing the docs/ section that states the same rule.
NOT_YET_CITING_DOCS: set[str] = set()
# Files that must name the pattern to test for it.
NAMES_THE_PATTERN = {"tests/project/test_docs.py"}


def _excepted(rel: str) -> bool:
    return rel in NAMES_THE_PATTERN or any(
        rel.startswith(p[:-1]) if p.endswith("*") else rel == p for p in NOT_YET_CITING_DOCS
    )


def test_outside_citation_pattern():
    assert OUTSIDE_CITATION_RE.search("as DESIGN §4 says") and OUTSIDE_CITATION_RE.search(
        "(issue 3)"
    )
    assert not OUTSIDE_CITATION_RE.search(
        "docs/data-contract.md §3.2, paper §IV-A, an issue of taste"
    )


def test_no_citation_points_outside_the_repo():
    bad = []
    for path in repo_files():
        rel = path.relative_to(ROOT).as_posix()
        if _excepted(rel):
            continue
        for n, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
            if OUTSIDE_CITATION_RE.search(line):
                bad.append(f"{rel}:{n}: {line.strip()[:80]}")
    assert bad == [], "cite docs/<file>.md §N instead:\n" + "\n".join(bad)


# The map of docs/architecture.md §3: one row per subpackage, `| `pkg/sub/` | what it owns |`.
MAP_ROW_RE = re.compile(r"^\| `((?:mmcd_data|mmcd_model|cli)/[a-z0-9_]+/)` \|", re.MULTILINE)


def _map_rows(text: str) -> list[str]:
    """The subpackages the map of docs/architecture.md §3 lists (the section's text before §3.1)."""
    section = re.search(r"^## 3\. .*?^### 3\.1 ", text, re.MULTILINE | re.DOTALL)
    assert section, "docs/architecture.md: no section 3 with a 3.1 below it"
    return MAP_ROW_RE.findall(section.group(0))


def subpackage_folders() -> set[str]:
    """Every folder below a top-level package that holds Python modules."""
    return {
        source.parent.relative_to(ROOT).as_posix() + "/"
        for package in ("mmcd_data", "mmcd_model", "cli")
        for source in (ROOT / package).rglob("*.py")
        if source.parent != ROOT / package
    }


def test_map_rows_parser():
    text = (
        "## 3. Packages\n\n| subpackage | owns |\n|---|---|\n| `mmcd_model/nets/` | networks |\n"
        "| `mmcd_data/sim/` | the generator |\n\n### 3.1 `mmcd_data`\n\n"
        "| `mmcd_data/x/` | not the map |\n"
    )
    assert _map_rows(text) == ["mmcd_model/nets/", "mmcd_data/sim/"]


def test_the_architecture_map_matches_the_folders():
    """Each subpackage folder has its row in the map, and each row names a folder that exists."""
    listed = _map_rows((ROOT / "docs" / "architecture.md").read_text())
    assert len(listed) == len(set(listed)), "a subpackage listed twice"
    folders = subpackage_folders()
    assert folders - set(listed) == set(), (
        "subpackages missing from the map of docs/architecture.md §3"
    )
    assert set(listed) - folders == set(), (
        "the map of docs/architecture.md §3 lists folders that do not exist"
    )
