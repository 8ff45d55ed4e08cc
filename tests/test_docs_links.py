"""The README and docs/ point at what exists: every relative link and image (and its
``#anchor``) resolves, every repository file named in backticks exists, and no doc names a
machine-local path."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
_LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
# a repository path in backticks with a file extension: `switched_marl/bench/plots.py`
_PATH = re.compile(
    r"`((?:switched_marl|benchmarks|envs|algorithms|tests|examples|docs|\.ci)/[\w./-]+\.\w+)`"
)
_LOCAL = re.compile(r"(?<![\w.])/(?:work|home|root|tmp|Users)/[\w.-]")


def _anchors(markdown: str) -> set[str]:
    """GitHub's heading anchors: lower case, punctuation dropped, spaces to hyphens."""
    out = set()
    for heading in re.findall(r"^#{1,6}\s+(.+?)\s*$", markdown, flags=re.MULTILINE):
        text = re.sub(r"[`*_]|\[([^\]]*)\]\([^)]*\)", r"\1", heading).strip().lower()
        out.add(re.sub(r"[^\w\- ]", "", text).replace(" ", "-"))
    return out


def _targets(doc: Path) -> list[tuple[str, str]]:
    text = re.sub(r"```.*?```", "", doc.read_text(encoding="utf-8"), flags=re.DOTALL)
    return [(m.group(1), doc.name) for m in _LINK.finditer(text)]


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_links_and_images_resolve(doc: Path) -> None:
    broken = []
    for target, _ in _targets(doc):
        if re.match(r"^[a-z]+:", target):  # http(s), mailto: not checked offline
            continue
        path, _, anchor = target.partition("#")
        file = (doc.parent / path).resolve() if path else doc
        if not file.exists():
            broken.append(f"{target} (no such file)")
        elif anchor and file.suffix == ".md" and anchor not in _anchors(file.read_text("utf-8")):
            broken.append(f"{target} (no heading #{anchor} in {file.name})")
    assert not broken, f"{doc.name}: {broken}"


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_named_repository_files_exist_and_no_machine_local_paths(doc: Path) -> None:
    text = doc.read_text(encoding="utf-8")
    missing = sorted({p for p in _PATH.findall(text) if not (REPO / p).exists()})
    assert not missing, f"{doc.name} names files that are not in the repository: {missing}"
    local = sorted({m.group(0) for m in _LOCAL.finditer(text)})
    assert not local, f"{doc.name} names machine-local paths: {local}"


def test_the_checker_finds_a_broken_link_and_a_missing_anchor(tmp_path: Path) -> None:
    doc = tmp_path / "x.md"
    doc.write_text("# Top part\n[a](x.md#top-part) [b](nope.md) [c](x.md#nothing)\n")
    found = [t for t, _ in _targets(doc)]
    assert found == ["x.md#top-part", "nope.md", "x.md#nothing"]
    assert _anchors(doc.read_text()) == {"top-part"}
    with pytest.raises(AssertionError, match=r"nope\.md \(no such file\).*#nothing"):
        test_links_and_images_resolve(doc)
