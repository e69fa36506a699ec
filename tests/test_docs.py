"""The documentation holds together: README.md and docs/*.md link only to files (and headings) that
exist, every document a Python file cites exists, the README stays a newcomer's page (at most 160
lines), and the pages describe the stack, not the history of its work (no issue numbers, no branch
names)."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]

#: Paths cited in the code that name another project's files, not this one's (the ODrive
#: repository's documentation, which the vendor-layout test reads its facts from).
EXTERNAL = {"docs/_static/can-protocol.csv", "docs/can-protocol.rst"}

#: The work's own branch names, which must not be part of the documentation.
BRANCH_NAMES = ("ekf2", "fricfix", "mudrop", "step02")

_LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
_FENCE = re.compile(r"^(```|~~~)")
_CITED = re.compile(r"(?<![\w/.-])((?:docs/[\w./-]+)|(?:[\w/-]+\.md))")


def _prose(text: str) -> str:
    """The page without its fenced code blocks (a link inside one is not a link)."""
    out, fenced = [], False
    for line in text.splitlines():
        if _FENCE.match(line.strip()):
            fenced = not fenced
            continue
        if not fenced:
            out.append(line)
    return "\n".join(out)


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation other than '-' and '_' dropped, spaces to '-'."""
    text = re.sub(r"[`*]", "", heading.strip().lower())
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", text)
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def _anchors(page: Path) -> set[str]:
    slugs: dict[str, int] = {}
    out = set()
    for line in _prose(page.read_text(encoding="utf-8")).splitlines():
        match = re.match(r"^#{1,6}\s+(.*)$", line)
        if not match:
            continue
        slug = _slug(match.group(1))
        n = slugs.get(slug, 0)
        slugs[slug] = n + 1
        out.add(slug if n == 0 else f"{slug}-{n}")
    return out


def _links(page: Path) -> list[str]:
    return _LINK.findall(_prose(page.read_text(encoding="utf-8")))


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_point_to_files_and_headings_that_exist(page):
    broken = []
    for target in _links(page):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # https:, mailto:, rerun+http: ...
            continue
        path, _, anchor = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        if not dest.exists():
            broken.append(f"{target}: no such file")
        elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
            broken.append(f"{target}: no heading with that anchor in {dest.relative_to(ROOT)}")
    assert not broken, f"{page.relative_to(ROOT)}: " + "; ".join(broken)


def _code_files() -> list[Path]:
    """The Python files and the shipped TOML files (whose comments cite documents too)."""
    listed = subprocess.run(
        ["git", "ls-files", "*.py", "*.toml"], cwd=ROOT, capture_output=True, text=True, check=False
    ).stdout.split()
    files = [ROOT / name for name in listed] if listed else [*ROOT.glob("**/*.py"), *ROOT.glob("**/*.toml")]
    return [f for f in files if ".venv" not in f.parts and f.exists()]


def test_every_document_the_code_cites_exists():
    missing = []
    for file in _code_files():
        for number, line in enumerate(file.read_text(encoding="utf-8").splitlines(), 1):
            for cited in _CITED.findall(line):
                cited = cited.rstrip(".")
                if cited in EXTERNAL or not (cited.startswith("docs/") or cited.endswith(".md")):
                    continue
                if not (ROOT / cited).exists():
                    missing.append(f"{file.relative_to(ROOT)}:{number}: {cited}")
    assert not missing, "documents cited but absent:\n" + "\n".join(missing)


def test_readme_is_a_short_page():
    lines = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 160, f"README.md has {len(lines)} lines; details belong in docs/"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_pages_describe_the_stack_not_the_history_of_its_work(page):
    text = page.read_text(encoding="utf-8")
    found = re.findall(r"\bissues? \d+|\bissue-\d+", text, flags=re.IGNORECASE)
    found += [name for name in BRANCH_NAMES if re.search(rf"\b{name}\b", text)]
    found += re.findall(r"\bthis (?:session|branch)\b", text, flags=re.IGNORECASE)
    assert not found, f"{page.relative_to(ROOT)}: {sorted(set(found))}"
