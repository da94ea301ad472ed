"""The README and docs/ hold together: the README stays short and free of commit hashes, every
relative link resolves, and the README's quality table is what ``bench/results_table.py`` makes
from the result files it names (so the two cannot drift)."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

import results_table  # noqa: E402

DOCUMENTS = [ROOT / "README.md", ROOT / "CHANGELOG.md", *sorted((ROOT / "docs").rglob("*.md"))]
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
COMMIT = re.compile(r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}\b")


def test_readme_is_short_and_has_no_commit_hashes():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    assert len(text.splitlines()) <= 150
    assert COMMIT.findall(text) == []


@pytest.mark.parametrize("document", DOCUMENTS, ids=lambda path: str(path.relative_to(ROOT)))
def test_relative_links_resolve(document):
    broken = []
    for target in LINK.findall(document.read_text(encoding="utf-8")):
        if re.match(r"[a-z]+:", target) or target.startswith("#"):
            continue
        if not (document.parent / target.split("#")[0]).exists():
            broken.append(target)
    assert broken == []


def test_every_experiment_page_is_in_the_index():
    index = (ROOT / "docs" / "README.md").read_text(encoding="utf-8")
    for page in (ROOT / "docs" / "experiments").glob("*.md"):
        assert f"experiments/{page.name}" in index


def test_readme_table_is_the_scripts_output():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    match, paths = results_table.readme_table(text)
    assert match["table"] == results_table.render(paths)
    check = subprocess.run([sys.executable, str(ROOT / "bench" / "results_table.py"), "--check"], cwd=ROOT,
                           capture_output=True, text=True)
    assert check.returncode == 0, check.stdout + check.stderr


def _anchors(page: Path) -> set[str]:
    """The anchors of a Markdown page: explicit ``<a id="...">`` ones and GitHub's heading slugs."""
    text = page.read_text(encoding="utf-8")
    slugs = {re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")
             for heading in re.findall(r"^#+ (.*)$", text, re.M)}
    return slugs | set(re.findall(r'<a id="([^"]+)"></a>', text))


def test_docs_pages_named_in_the_code_exist():
    """A docstring that sends the reader to ``docs/...md#anchor`` names a page and anchor that exist."""
    missing = []
    for source in sorted([*ROOT.glob("core/**/*.py"), *ROOT.glob("capture/**/*.py"), *ROOT.glob("app/**/*.py"),
                          *ROOT.glob("bench/*.py")]):
        for page, anchor in re.findall(r"(docs/[\w/.-]+\.md)(?:#([\w-]+))?", source.read_text(encoding="utf-8")):
            path = ROOT / page
            if not path.exists() or (anchor and anchor not in _anchors(path)):
                missing.append(f"{source.relative_to(ROOT)}: {page}{'#' + anchor if anchor else ''}")
    assert missing == []
