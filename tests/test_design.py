"""The design notes the code cites (``DESIGN.md §n``) are docs/DESIGN.md, and every cited section exists."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
NOTES = ROOT / "docs" / "DESIGN.md"
CITATION = re.compile(r"DESIGN\.md (§\d+(?:(?:–|-|, | and )§\d+)*)")


def _sources() -> list[Path]:
    files = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    for folder in ("tuner", "tests", "tools", "benchmarks"):
        for pattern in ("*.py", "*.md", "*.toml"):
            files += sorted((ROOT / folder).rglob(pattern))
    return [f for f in files if f.is_file()]


def test_every_cited_section_of_the_design_notes_exists() -> None:
    sections = {int(n) for n in re.findall(r"^## (\d+)\. ", NOTES.read_text(), flags=re.MULTILINE)}
    assert sections == set(range(1, len(sections) + 1)) and len(sections) >= 10
    cited: dict[int, list[str]] = {}
    for path in _sources():
        for match in CITATION.finditer(path.read_text(encoding="utf-8")):
            for number in re.findall(r"§(\d+)", match.group(1)):
                cited.setdefault(int(number), []).append(str(path.relative_to(ROOT)))
    assert sum(len(v) for v in cited.values()) >= 25, "the citations are found"
    missing = {n: where for n, where in cited.items() if n not in sections}
    assert not missing, f"cited sections missing from docs/DESIGN.md: {missing}"


def test_the_design_notes_are_named_where_they_are() -> None:
    """No pointer to a copy outside the repository ("the shared folder's DESIGN.md")."""
    for path in _sources():
        if path == Path(__file__).resolve():
            continue
        text = path.read_text(encoding="utf-8")
        assert "DESIGN.md` of the project's shared folder" not in text, path
        assert "../shared/" not in text, path
