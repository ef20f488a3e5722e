"""The README is a front door (the two commands first, at most 300 lines) and every link in it and
in docs/ resolves: the file exists, and a ``#anchor`` names one of that file's headings."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = sorted((ROOT / "docs").glob("*.md"))
LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)\)")


def anchors(path):
    """GitHub's heading anchors: lower case, punctuation but '-' and '_' dropped, spaces -> '-'."""
    found, text = set(), path.read_text()
    text = re.sub(r"```.*?```", "", text, flags=re.S)  # a '#' comment in a code block is no heading
    for heading in re.findall(r"^#{1,6}\s+(.*?)\s*#*\s*$", text, flags=re.M):
        heading = re.sub(r"`([^`]*)`", r"\1", heading)
        heading = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading)
        slug = re.sub(r"[^\w\- ]", "", heading.lower()).replace(" ", "-")
        base, n = slug, 1
        while slug in found:  # repeated headings get -1, -2, ...
            slug, n = f"{base}-{n}", n + 1
        found.add(slug)
    return found


def links(path):
    text = re.sub(r"```.*?```", "", path.read_text(), flags=re.S)
    text = re.sub(r"`[^`\n]*`", "", text)  # a link inside a code span is text, not a link
    return LINK.findall(text)


def test_readme_opens_with_the_two_commands_and_is_short():
    text = README.read_text()
    lines = text.splitlines()
    assert len(lines) <= 300, f"README.md: {len(lines)} lines; move detail into docs/"
    first_block = re.search(r"```(?:bash)?\n(.*?)```", text, flags=re.S)
    assert first_block and text.index("```") < 200, "the README must open with the two commands"
    commands = [line.split("#")[0].strip() for line in first_block.group(1).splitlines() if line.strip()]
    assert commands == ["experiments/run_experiment.sh", "tests/run_tests.sh"]
    assert (ROOT / ".ci" / "run").read_text().count("tests/run_tests.sh") == 1  # CI runs the README's command


def test_every_doc_is_linked_from_the_readme():
    linked = {(ROOT / target.split("#")[0]).resolve() for target in links(README)}
    assert not [d.name for d in DOCS if d.resolve() not in linked]


@pytest.mark.parametrize("path", [README, *DOCS], ids=lambda p: p.name)
def test_links_resolve(path):
    broken = []
    for target in links(path):
        if re.match(r"[a-z]+:", target):  # http(s), mailto: not checked offline
            continue
        file_part, _, anchor = target.partition("#")
        dest = (path.parent / file_part).resolve() if file_part else path
        if not dest.exists():
            broken.append(f"{target} (no such file)")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            broken.append(f"{target} (no heading #{anchor} in {dest.name})")
        elif not dest.is_relative_to(ROOT):
            broken.append(f"{target} (outside the repository)")
    assert not broken, f"{path.name}: " + "; ".join(broken)


def test_the_anchor_rule(tmp_path):
    probe = tmp_path / "probe.md"
    probe.write_text("# Table 1 and the paper's figures\n## Scale: 0.25-2x, `--scale`\n## Scale: 0.25-2x, `--scale`\n")
    assert anchors(probe) == {"table-1-and-the-papers-figures", "scale-025-2x---scale", "scale-025-2x---scale-1"}


def test_the_readme_headline_is_the_released_default_run():
    """The README's Table 1 is the one ``experiments/headline.py`` makes from the released copy of
    the default run (data/studies/small-w0/table1.json), and that copy's table1.md shows the same
    cells: the headline says what the default command gave, not an older run."""
    import json
    import sys

    sys.path.insert(0, str(ROOT / "experiments"))
    import headline

    study = ROOT / "data" / "studies" / "small-w0"
    doc = json.loads((study / "table1.json").read_text())
    lines = headline.table(doc)
    text = README.read_text()
    assert "\n".join(lines) in text, "README.md's headline table is not data/studies/small-w0's"
    assert "data/studies/small-w0" in text
    md = (study / "table1.md").read_text()
    gat = doc["recall"]["0.25m_2deg"]["gat-sum"]
    assert f"{gat['mean'][0]:.3f} ± {gat['spread'][0]:.3f}" in md.split("# Table 1 of the paper")[0]
    records = json.loads((study / "results.json").read_text())
    assert {r["method"] for r in records} == {"full", *headline.COLUMNS}
    assert all(not r["eval"].startswith("/") for r in records)  # folders relative to the run
