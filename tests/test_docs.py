"""The documentation lives in the repository: every ``docs/<page>.md`` a source file cites exists, and
so does every section it names (docs/architecture.md; issue 13: no contract outside the repository)."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SOURCES = [
    p
    for d in ("goinav_sim", "goinav_data", "geomamba", "eval", "tests")
    for p in sorted((ROOT / d).rglob("*.py"))
] + [ROOT / "goinav_cli.py", ROOT / "README.md", ROOT / "Makefile", *sorted((ROOT / "scripts").glob("*"))]
# docs/<page>.md, optionally followed by: section "A" | sections "A", "B" | "A" (the short form).
CITE = re.compile(r'docs/([a-z_]+\.md)(?:,\s+(?:sections?\s+)?((?:"[^"]+"(?:,\s*|\s+and\s+)?)+))?')


def headings(page: Path) -> set[str]:
    return {m.group(1).strip() for m in re.finditer(r"^#+ (.+)$", page.read_text(), re.M)}


def citations() -> list[tuple[str, str, str | None]]:
    out = []
    for src in SOURCES:
        text = src.read_text()
        for m in CITE.finditer(text):
            sections = [" ".join(s.split()) for s in re.findall(r'"([^"]+)"', m.group(2) or "")]
            out += [(src.name, m.group(1), s) for s in sections] or [(src.name, m.group(1), None)]
    return out


def test_every_cited_page_and_section_exists():
    cites = citations()
    assert len(cites) > 50  # the code cites docs/ throughout; a broken pattern would find nothing
    bad = []
    for src, page, section in cites:
        path = ROOT / "docs" / page
        if not path.is_file():
            bad.append(f"{src}: docs/{page} does not exist")
        elif section is not None and section not in headings(path):
            bad.append(f"{src}: docs/{page} has no section {section!r}")
    assert not bad, "\n".join(bad)


def test_no_reference_leaves_the_repository():
    bad = [
        f"{src.relative_to(ROOT)}: {m.group(0)}"
        for src in SOURCES
        for m in re.finditer(r"\b(?:CONTRACTS|FACTS|ARCHITECTURE)\.md\b|\bshared[/]", src.read_text())
        if src.name != "test_docs.py"
    ]
    assert not bad, "\n".join(bad)
