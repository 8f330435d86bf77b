"""The documentation's shape: every page in a toctree exists, no page is longer than about 800 lines, the
changelog is by release, and the reference speaks of the product, not of how it was made. CI builds the
site itself with warnings as errors (`.ci/run`)."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
MAX_LINES = 800
# words about how or when something was made, not what it is
PROCESS_WORDS = re.compile(r"\b(session|sitting|worktree|quiet machine|loaded machine|late night|latest:)", re.IGNORECASE)


def pages() -> list[Path]:
    return sorted(p for p in DOCS.rglob("*.md") if "_build" not in p.parts)


def toctree_entries(page: Path) -> list[str]:
    entries, inside = [], False
    for line in page.read_text().splitlines():
        if line.startswith("```{toctree}"):
            inside = True
        elif inside and line.startswith("```"):
            inside = False
        elif inside and line.strip() and not line.startswith(":"):
            entries.append(line.strip())
    return entries


def test_every_toctree_entry_is_a_page():
    missing = [
        f"{page.relative_to(DOCS)}: {entry}"
        for page in pages()
        for entry in toctree_entries(page)
        if not (page.parent / f"{entry}.md").exists() and not (page.parent / f"{entry}.rst").exists()
    ]
    assert not missing, f"toctree entries without a page: {missing}"


@pytest.mark.parametrize("page", pages(), ids=lambda p: str(p.relative_to(DOCS)))
def test_no_page_is_longer_than_about_800_lines(page):
    assert len(page.read_text().splitlines()) <= MAX_LINES


def test_the_changelog_is_by_release():
    text = (ROOT / "CHANGELOG.md").read_text()
    releases = re.findall(r"^## Release (\d+\.\d+\.\d+)", text, re.MULTILINE)
    assert releases[-1] == "0.1.0" and len(releases) == len(set(releases))
    categories = set(re.findall(r"^### (.+)$", text, re.MULTILINE))
    assert categories <= {"Breaking Changes", "New Features", "Bug Fixes", "Others", "Documentation"}


def test_no_process_words_in_the_reference():
    files = [*pages(), ROOT / "README.md", ROOT / "CHANGELOG.md", *sorted((ROOT / "hyperparams").glob("*.yml"))]
    hits = [
        f"{path.relative_to(ROOT)}:{number}: {line.strip()}"
        for path in files
        for number, line in enumerate(path.read_text().splitlines(), 1)
        if PROCESS_WORDS.search(line)
    ]
    assert not hits, "\n".join(hits)
