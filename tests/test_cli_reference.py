"""The generated pages stay current and every link in the manual leads somewhere.

docs/cli.md is `python -m wp_data.cli.reference` over the argparse tree; the tables of
benchmarks/README.md are `benchmarks/table.py` over benchmarks/results/*.json. A new flag, a
changed help text or a new result without the regenerated page fails here, and so does a
relative link in README.md, docs/*.md or benchmarks/README.md to a file that is not there.
"""
from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import pytest

from wp_data.cli import build_parser
from wp_data.cli.reference import cli_reference, write_cli_reference

REPO = Path(__file__).resolve().parents[1]
PAGES = [REPO / "README.md", REPO / "CHANGELOG.md", REPO / "benchmarks" / "README.md",
         *sorted((REPO / "docs").glob("*.md"))]


def test_committed_cli_reference_is_current():
    assert (REPO / "docs" / "cli.md").read_text() == cli_reference(), \
        "docs/cli.md is stale: run `.venv/bin/python -m wp_data.cli.reference`"


def test_the_cli_reference_names_every_command_and_flag(tmp_path):
    text = write_cli_reference(tmp_path / "cli.md").read_text()
    for sub in build_parser()._subparsers._group_actions[0].choices:
        assert f"## `wp-data {sub}" in text, sub
    for flag in ("`--out OUT`", "`--fail-on", "`--write-profile", "`--resume`", "`--engine {local,ray}`"):
        assert flag in text, flag
    shards = text[text.index("## `wp-data shards build`"):text.index("## `wp-data shards verify`")]
    assert "default: 64" in shards and "(default: 10)" in shards     # defaults, as --help shows them


def _benchmarks_table():
    spec = importlib.util.spec_from_file_location("benchmarks_table", REPO / "benchmarks" / "table.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_benchmarks_readme_tables_are_current():
    table = _benchmarks_table()
    text = (REPO / "benchmarks" / "README.md").read_text()
    assert text == table.render(text), "benchmarks/README.md is stale: run `.venv/bin/python benchmarks/table.py`"
    for name in table.TABLES:
        assert f"<!-- table {name}: generated" in text, name


def test_every_results_file_a_table_reads_exists():
    table = _benchmarks_table()
    for name, *_ in table.ROWS:
        assert (REPO / "benchmarks" / "results" / name).is_file(), name


def _links(page: Path) -> list[str]:
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)       # code blocks hold commands, not links
    return re.findall(r"\]\(([^)\s]+)\)", text)


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(REPO)))
def test_every_relative_link_points_at_an_existing_file(page):
    assert page.is_file(), page
    broken = []
    for link in _links(page):
        if re.match(r"[a-z]+://|mailto:", link):
            continue
        path, _, anchor = link.partition("#")
        target = (page.parent / path).resolve() if path else page
        if not target.exists():
            broken.append(link)
        elif anchor and target.suffix == ".md" and anchor not in _anchors(target):
            broken.append(link)
    assert not broken, f"{page.relative_to(REPO)}: broken links {broken}"


def _anchors(page: Path) -> set[str]:
    """GitHub's heading anchors: lower case, punctuation dropped, spaces to hyphens."""
    heads = re.findall(r"^#+ (.+)$", re.sub(r"```.*?```", "", page.read_text(), flags=re.S), flags=re.M)
    return {re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-") for h in heads}


def test_the_docs_index_lists_every_page():
    index = (REPO / "docs" / "index.md").read_text()
    for page in sorted((REPO / "docs").glob("*.md")):
        if page.name != "index.md":
            assert f"]({page.name})" in index, f"docs/index.md does not list {page.name}"


def test_no_dates_or_issue_numbers_in_the_manual():
    """History lives in CHANGELOG.md; the README and docs/ say what is, not when it became so."""
    history = re.compile(r"20\d\d-\d\d-\d\d|\bIssue \d|issue[ -]#?\d|round (one|two|three)\b", re.I)
    for page in [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]:
        hits = [line for line in page.read_text().splitlines() if history.search(line)]
        assert not hits, f"{page.relative_to(REPO)}: {hits[:3]}"
