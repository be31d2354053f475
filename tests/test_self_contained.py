"""The repository stands on its own: no text points outside it, and every citation of the paper page resolves.

Product text cites the paper through its own summary page, docs/paper.md, followed by a section name in double
quotes. Those section names must be headings of that page, so a renamed heading cannot leave dangling citations.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "docs" / "paper.md"

# The forbidden strings, built from pieces so that this file does not contain them itself.
FORBIDDEN = ("shared" + "/", "FA" + "CTS", "the " + "iss" + "ue")

#: The sections the code cites; the page may have more (subsections such as "Baselines").
REQUIRED_SECTIONS = (
    "LiDAR geometry",
    "Camera projection (KITTI)",
    "The feature warp",
    "SqueezeSeg (range branch)",
    "FuseSeg (RGB branch and fusion)",
    "Results to compare with",
)

# Built from pieces too: the examples of test_citation_pattern below must not read as citations of this file.
_NAME = "docs/" + "paper.md"
_PAGE = re.escape(_NAME)
# A citation: the page name, optionally in ``literal`` quotes and followed by ", section(s)", then one quoted
# section name, or two joined by "and" (the second may sit on the next line of a docstring or comment).
_CITATION = re.compile(
    _PAGE + r"(?:``)?,?\s+(?:sections?\s+)?\"([^\"\n]+)\"(?:\s+and\s+(?:#:?\s*)?\"([^\"\n]+)\")?",
)


def _tracked_text_files() -> dict[str, str]:
    """Path -> text of every tracked file that exists and is not binary (a NUL byte in its first 8 KiB)."""
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout: the tracked files are unknown")
    listing = subprocess.run(
        ["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True, timeout=60
    ).stdout.decode()
    texts = {}
    for name in filter(None, listing.split("\0")):
        path = ROOT / name
        if not path.is_file():  # deleted in the working tree, not yet in the index
            continue
        raw = path.read_bytes()
        if b"\0" in raw[:8192]:
            continue
        texts[name] = raw.decode("utf-8", errors="replace")
    return texts


@pytest.fixture(scope="module")
def tracked() -> dict[str, str]:
    return _tracked_text_files()


def _headings(markdown: str) -> list[str]:
    return [m.group(2).strip() for m in re.finditer(r"^(#{1,6})\s+(.+?)\s*#*\s*$", markdown, flags=re.MULTILINE)]


def test_paper_page_has_the_cited_sections() -> None:
    assert PAPER.is_file(), f"{PAPER.relative_to(ROOT)} is missing"
    headings = _headings(PAPER.read_text())
    missing = [s for s in REQUIRED_SECTIONS if s not in headings]
    assert not missing, f"{PAPER.relative_to(ROOT)} lacks the sections {missing}; it has {headings}"
    # The required ones are top-level sections (##), so that a citation names a section, not a bullet.
    level2 = re.findall(r"^## (.+?)\s*$", PAPER.read_text(), flags=re.MULTILINE)
    assert set(REQUIRED_SECTIONS) <= set(level2), f"not all of {REQUIRED_SECTIONS} are '## ' headings: {level2}"


def test_no_tracked_file_points_outside_the_repository(tracked: dict[str, str]) -> None:
    assert tracked, "git ls-files listed no text file"
    hits = [
        f"{name}:{lineno}: {line.strip()[:100]}"
        for name, text in tracked.items()
        for lineno, line in enumerate(text.splitlines(), start=1)
        if any(word in line for word in FORBIDDEN)
    ]
    assert not hits, f"tracked files contain one of {FORBIDDEN}:\n" + "\n".join(hits)


def test_every_paper_citation_names_a_section(tracked: dict[str, str]) -> None:
    headings = set(_headings(PAPER.read_text()))
    citations = [
        (name, text.count("\n", 0, m.start()) + 1, section)
        for name, text in tracked.items()
        for m in _CITATION.finditer(text)
        for section in m.groups()
        if section is not None
    ]
    # The code cites the page in dozens of places; finding none means the pattern broke, not that all is well.
    assert len(citations) >= 10, f"only {len(citations)} citations found: {citations}"
    dangling = [f"{name}:{lineno}: {section!r}" for name, lineno, section in citations if section not in headings]
    assert not dangling, f"citations of sections that {PAPER.name} does not have ({sorted(headings)}):\n" + "\n".join(
        dangling
    )


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        (f'see {_NAME} "The feature warp": order 1', ["The feature warp"]),
        (f'(``{_NAME}``, section "SqueezeSeg (range branch)").', ["SqueezeSeg (range branch)"]),
        (f'(``{_NAME}``, sections "A b"\nand "C (d)").', ["A b", "C (d)"]),
        (f'#: {_NAME}, section "X" and\n#: "Y"', ["X", "Y"]),
        (f"the figures of {_NAME} (19.3k correspondences)", []),
    ],
)
def test_citation_pattern(text: str, expected: list[str]) -> None:
    # The pattern is the test's own machinery: pin what it recognises, so a change to it cannot hide citations.
    found = [s for m in _CITATION.finditer(text) for s in m.groups() if s is not None]
    assert found == expected
