"""Every reference in the README, the docs and the code resolves inside the repository (a clone has no
``../shared``): relative links, ``docs/…`` paths, ``docs/NAME.md §N`` sections, and an entry in
docs/filter.md for every erratum E1–E20 the code or the tests name."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
CODE = [*sorted((ROOT / "agof_viz").rglob("*.py")),
        *sorted(f for f in (ROOT / "tests").glob("*.py") if f.name != "test_docs.py")]
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
DOCS_PATH = re.compile(r"(?<![\w/])docs/[\w./-]*[\w/]")
SECTION = re.compile(r"docs/([\w-]+\.md)`?\s+§\s?(E\d+|\d+(?:\.\d+)?)")
BARE_SECTION = re.compile(r"(?<!docs/filter\.md )(?<!docs/filter\.md` )§(\d+(?:\.\d+)?)")
ERRATUM = re.compile(r"\bE(\d{1,2})\b(?:\s?[–-]\s?E?(\d{1,2})\b)?")


def _text(path: Path) -> str:
    return path.read_text(encoding="utf-8")


def _headings(page: Path) -> list[str]:
    return [line.lstrip("#").strip() for line in _text(page).splitlines() if line.startswith("#")]


def _has_section(page: Path, section: str) -> bool:
    """A heading of ``page`` that begins with ``§N``, ``N`` or ``N.`` (or ``EN`` for an erratum)."""
    names = [section] if section.startswith("E") else [f"§{section}", section, f"{section}."]
    return any(h == n or h.startswith(n + " ") for h in _headings(page) for n in names)


def _where(path: Path, text: str, pos: int) -> str:
    return f"{path.relative_to(ROOT)}:{text.count(chr(10), 0, pos) + 1}"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_every_relative_link_and_docs_path_exists(page):
    text = _text(page)
    missing = []
    for m in LINK.finditer(text):
        target = m.group(1).split("#", 1)[0]
        if target and "://" not in target and not target.startswith("mailto:"):
            if not (page.parent / target).exists():
                missing.append(f"{_where(page, text, m.start())}: link {target}")
    for m in DOCS_PATH.finditer(text):
        if not (ROOT / m.group(0)).exists():
            missing.append(f"{_where(page, text, m.start())}: {m.group(0)}")
    assert not missing, "\n".join(missing)


def test_every_docs_path_named_in_the_code_exists():
    missing = [f"{_where(f, t, m.start())}: {m.group(0)}" for f in CODE for t in [_text(f)]
               for m in DOCS_PATH.finditer(t) if not (ROOT / m.group(0)).exists()]
    assert not missing, "\n".join(missing)


def test_every_section_reference_names_a_heading_of_that_page():
    bad = []
    for f in [*PAGES, *CODE]:
        text = _text(f)
        for m in SECTION.finditer(text):
            page, section = ROOT / "docs" / m.group(1), m.group(2)
            if not (page.is_file() and _has_section(page, section)):
                bad.append(f"{_where(f, text, m.start())}: docs/{m.group(1)} §{section}")
    assert not bad, "\n".join(bad)


def test_the_filters_bare_section_numbers_are_docs_filter_md_sections():
    """agof.py and fields.py cite docs/filter.md's sections by number alone (agof.py says so at the top);
    the paper's own sections are Roman (§IV-D2) and do not match."""
    filter_md = ROOT / "docs" / "filter.md"
    bad = []
    for f in (ROOT / "agof_viz" / "filters" / "agof.py", ROOT / "agof_viz" / "filters" / "fields.py"):
        text = _text(f)
        bad += [f"{_where(f, text, m.start())}: §{m.group(1)}" for m in BARE_SECTION.finditer(text)
                if not _has_section(filter_md, m.group(1))]
    assert not bad, "\n".join(bad)


def test_every_erratum_named_anywhere_has_its_entry_in_docs_filter_md():
    filter_md = ROOT / "docs" / "filter.md"
    named: dict[int, str] = {}
    for f in [*PAGES, *CODE]:
        text = _text(f)
        for m in ERRATUM.finditer(text):
            first = int(m.group(1))
            last = int(m.group(2)) if m.group(2) else first
            for n in range(first, max(first, last) + 1):
                named.setdefault(n, _where(f, text, m.start()))
    assert set(range(1, 21)) <= set(named)  # the code and tests name all twenty
    missing = [f"{where}: E{n}" for n, where in sorted(named.items()) if not _has_section(filter_md, f"E{n}")]
    assert not missing, "\n".join(missing)
    entries = [h.split()[0] for h in _headings(filter_md) if re.match(r"E\d+ ", h)]
    assert entries == [f"E{n}" for n in range(1, 21)]  # one each, in order
