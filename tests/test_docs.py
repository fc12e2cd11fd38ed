"""The user documentation holds together: every relative link of README.md and of the pages under docs/ names a
file or folder of the checkout, README.md stays short, and it names no work periods or commits."""

import re
from pathlib import Path
from urllib.parse import unquote

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").rglob("*.md"))]
README_MAX_LINES = 200

FENCE = re.compile(r"^(```|~~~).*?^\1", re.MULTILINE | re.DOTALL)
CODE_SPAN = re.compile(r"(`+)(?!`).*?(?<!`)\1(?!`)", re.DOTALL)
INLINE_LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\[\]]*\])*\]\(\s*(<[^>]*>|[^()\s]+)(?:\s+(?:\"[^\"]*\"|'[^']*'))?\s*\)")
REFERENCE_LINK = re.compile(r"^ {0,3}\[[^\]]+\]:\s*(<[^>]*>|\S+)", re.MULTILINE)
HTML_LINK = re.compile(r"<(?:img|a)\b[^>]*?\b(?:src|href)=\"([^\"]+)\"", re.IGNORECASE)
SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*:")
WORK_PERIOD = re.compile(r"\bsession\s+\d+", re.IGNORECASE)
COMMIT_HASH = re.compile(r"\bcommits?\W{1,3}[0-9a-f]{7,40}\b|\b[0-9a-f]{7,40}\W{1,3}commit", re.IGNORECASE)


def link_targets(markdown: str) -> list[str]:
    """The targets of a page's markdown links and images (inline, reference-style and HTML), code left out."""
    text = CODE_SPAN.sub("", FENCE.sub("", markdown))
    found = [m.group(1) for pattern in (INLINE_LINK, REFERENCE_LINK, HTML_LINK) for m in pattern.finditer(text)]
    return [target.strip("<>") for target in found]


def relative_path(target: str) -> str | None:
    """The file part of a relative link (anchor and query stripped, %-escapes decoded); None for a link with a
    scheme (http, https, mailto) or to an anchor of the same page."""
    if SCHEME.match(target):
        return None
    path = unquote(re.split(r"[#?]", target, maxsplit=1)[0])
    return path or None


def resolve(page: Path, path: str) -> Path:
    """Where a relative link of ``page`` points: from the repository root if it starts with '/', else from the
    page's folder (as GitHub renders it)."""
    return ROOT / path.lstrip("/") if path.startswith("/") else page.parent / path


def _name(page: Path) -> str:
    return str(page.relative_to(ROOT))


def test_link_targets_are_found_outside_code_only():
    text = (
        '[a](docs/a.md) ![fig](img/f.png "title") [b](<with space.md>) [c](https://x.org) [d](#top)\n'
        "`[e](not/a/link.md)`\n```\n[f](nor/this.md)\n```\n[ref]: docs/ref.md\n"
    )
    paths = [relative_path(t) for t in link_targets(text)]
    assert [p for p in paths if p] == ["docs/a.md", "img/f.png", "with space.md", "docs/ref.md"]


@pytest.mark.parametrize("page", PAGES, ids=_name)
def test_every_relative_link_resolves(page):
    broken = []
    for target in link_targets(page.read_text(encoding="utf-8")):
        path = relative_path(target)
        if path is not None and not resolve(page, path).exists():
            broken.append(target)
    assert not broken, f"{_name(page)}: links to nothing: {broken}"


def test_readme_is_short():
    n_lines = len(README.read_text(encoding="utf-8").splitlines())
    assert n_lines < README_MAX_LINES, f"README.md has {n_lines} lines (under {README_MAX_LINES} wanted)"


def _written(page: Path) -> bool:
    """README.md and the docs pages written by hand: not the reports generated into docs/results/<grid>/."""
    results = ROOT / "docs" / "results"
    return page.parent == results or results not in page.parents


@pytest.mark.parametrize("page", [p for p in PAGES if _written(p)], ids=_name)
def test_no_work_periods_or_commits_are_named(page):
    lines = page.read_text(encoding="utf-8").splitlines()
    bad = [f"{i}: {line}" for i, line in enumerate(lines, 1) if WORK_PERIOD.search(line) or COMMIT_HASH.search(line)]
    assert not bad, f"{_name(page)} names work periods or commits:\n" + "\n".join(bad)


def test_the_docs_index_lists_every_page():
    index = ROOT / "docs" / "README.md"
    listed = {
        resolve(index, p).resolve() for t in link_targets(index.read_text(encoding="utf-8")) if (p := relative_path(t))
    }
    pages = [p for p in PAGES[1:] if p != index and _written(p)]
    missing = [_name(p) for p in pages if p.resolve() not in listed]
    assert not missing, f"docs/README.md does not link {missing}"
