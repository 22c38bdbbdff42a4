"""The README is an entry point a person reads; reference lives in docs/, built as a site."""

import re

import yaml

from tests.conftest import ROOT


def sentences(markdown: str) -> list[str]:
    """The prose sentences of a markdown text: code blocks, tables, headings and pictures left out;
    each list item starts anew, and a clause after a colon or semicolon that begins with a capital
    counts as a sentence of its own."""
    text = re.sub(r"```.*?```", "", markdown, flags=re.S)
    paragraphs, current = [], []
    for line in text.splitlines():
        if not line.strip() or line.startswith(("    ", "|", "#", "![", "<!--")):
            paragraphs.append(" ".join(current))
            current = []
            continue
        if re.match(r"\s*([-*]|\d+\.)\s", line):
            paragraphs.append(" ".join(current))
            current = []
        current.append(line.strip())
    paragraphs.append(" ".join(current))
    out = []
    for p in paragraphs:
        p = re.sub(r"`[^`]*`", "CODE", p)
        out += [s for s in re.split(r'(?<=[.!?:;])\s+(?=[A-Z*`("])', p) if s.strip()]
    return out


def test_the_readme_is_short_and_its_sentences_are_too():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 200
    long = [s for s in sentences(text) if len(s.split()) > 40]
    assert not long, long
    assert len(sentences(text)) > 20  # the splitter finds the sentences at all


def test_every_docs_page_is_in_the_site_and_every_readme_link_exists():
    nav = yaml.safe_load((ROOT / "mkdocs.yml").read_text())["nav"]
    pages = {next(iter(entry.values())) for entry in nav}
    assert pages == {p.name for p in (ROOT / "docs").glob("*.md")}
    for target in re.findall(r"\]\(([^)#]+)", (ROOT / "README.md").read_text()):
        assert (ROOT / target).is_file(), target


def test_no_tool_writes_into_the_readme():
    for path in [*(ROOT / "aoc").glob("*.py"), *(ROOT / "aoc_core").rglob("*.py"), *(ROOT / "bench").glob("*.py")]:
        assert '"README.md"' not in path.read_text(), path


def test_no_sentence_of_a_docs_page_is_over_40_words():
    long = {}
    for page in sorted((ROOT / "docs").glob("*.md")):
        if page.name != "results.md":  # generated tables and their captions
            long |= {
                f"{page.name}: {s[:80]}": len(s.split()) for s in sentences(page.read_text()) if len(s.split()) > 40
            }
    assert not long, long
    assert len(sentences((ROOT / "docs" / "active.md").read_text())) > 30  # the splitter finds sentences at all
