"""The README and the docs link only to files that exist, and the repository speaks of the
software, not of how it was made (no issue numbers, no work sessions, no run timestamps)."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", ROOT / "benchmarks" / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


def _relative_links(page: Path):
    text = re.sub(r"```.*?```", "", page.read_text(encoding="utf-8"), flags=re.S)  # not code
    for target in LINK.findall(text):
        if re.match(r"[a-z]+://|mailto:|#", target):
            continue
        yield target.split("#", 1)[0]


def test_every_relative_link_of_the_readme_and_the_docs_exists():
    missing = [
        f"{page.relative_to(ROOT)} -> {target}"
        for page in PAGES
        for target in _relative_links(page)
        if target and not (page.parent / target).exists()
    ]
    assert not missing, "\n".join(missing)


def test_the_link_check_sees_a_broken_link(tmp_path):
    page = tmp_path / "p.md"
    page.write_text("[a](missing.md) [b](https://example.org) [c](#top) ![d](p.md)\n```\n[e](nope.md)\n```\n")
    assert list(_relative_links(page)) == ["missing.md", "p.md"]


HISTORY = re.compile(
    r"\bissues?\s*#?\d+\b|\b(?:first|second|third|fourth|fifth|sixth|seventh|eighth) session\b"
    r"|\b\d{1,2}:\d{2}(?:-\d{1,2}:\d{2})? UTC\b",
    re.I,
)


def test_no_file_speaks_of_issues_work_sessions_or_run_times():
    files = [
        *PAGES,
        *sorted((ROOT / "src").rglob("*.py")),
        *sorted((ROOT / "tests").rglob("*.py")),
        *sorted((ROOT / "benchmarks").rglob("*.py")),
        *sorted((ROOT / "tools").rglob("*.py")),
        *sorted((ROOT / "src").rglob("*.toml")),
    ]
    found = []
    for path in files:
        for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            if HISTORY.search(line):
                found.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()[:100]}")
    assert not found, "\n".join(found)


def test_the_history_check_sees_history():
    # the phrases are put together from parts, so that this file itself stays clean
    tracker, work = "iss" + "ue", "ses" + "sion"
    assert HISTORY.search(f"as {tracker} 5 asked")
    assert HISTORY.search(f"at the sixth {work}'s final code")
    assert HISTORY.search("(18:41 " + "UTC)")
    assert not HISTORY.search("a therapy session of 30 trials")
