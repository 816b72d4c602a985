"""The README and docs/*.md refer only to files the repository holds.

Every relative markdown link (resolved from the file it is in) and every repository path named
in the text (``docs/x.md``, ``hrftc_gen/x.py``, ..., read from the repository's root; a glob
such as ``hrftc_gen/campaigns/generalisation*.toml`` must match a file) must exist inside the
repository, and nothing in it may point at notes that are not part of it.
"""

import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]

#: [text](target) and ![alt](target), with an optional "title".
LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
#: A path under one of the repository's top-level folders, not part of a longer path or word.
REPO_PATH = re.compile(r"(?<![\w./~-])(?:docs|hrftc_gen|templates|tests|generated)/"
                       r"[\w.*/{},<>-]*")
#: Notes outside the repository that its text must not name (spelled apart, so that this file
#: does not name them either).
FOREIGN = ("MODEL" + ".md", "DESIGN" + ".md", "shared" + "/")


def _inside(path: Path) -> bool:
    try:
        path.resolve().relative_to(REPO)
    except ValueError:
        return False
    return True


def _alternatives(pattern: str) -> list[str]:
    """``a{b,c}d`` -> [``abd``, ``acd``] (one brace group at a time)."""
    match = re.search(r"\{([^{}]*)\}", pattern)
    if not match:
        return [pattern]
    return [alt for choice in match.group(1).split(",")
            for alt in _alternatives(pattern[:match.start()] + choice + pattern[match.end():])]


def _exists(relative: str) -> bool:
    """A repository path as the text writes it (maybe a glob) names an existing file or folder."""
    for alternative in _alternatives(relative):
        if any(c in alternative for c in "*?["):
            if not any(_inside(p) for p in REPO.glob(alternative)):
                return False
        elif not (_inside(REPO / alternative) and (REPO / alternative).exists()):
            return False
    return True


def _links(doc: Path) -> list[str]:
    return LINK.findall(doc.read_text(encoding="utf-8"))


def _repo_paths(doc: Path) -> list[str]:
    text = LINK.sub(" ", doc.read_text(encoding="utf-8"))  # links are checked on their own
    paths = []
    for match in REPO_PATH.finditer(text):
        path = match.group(0).rstrip(".,:;")
        if "<" in path or ">" in path:  # a placeholder such as hrftc_<group>.c, not a file
            continue
        paths.append(path)
    return paths


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(REPO)))
def test_relative_links_point_at_files_in_the_repository(doc):
    links = _links(doc)
    broken = []
    for target in links:
        if re.match(r"[a-zA-Z][a-zA-Z0-9+.-]*:", target) or target.startswith("#"):
            continue  # a URL (https:, mailto:) or an anchor in the same file
        path = (doc.parent / target.split("#", 1)[0]).resolve()
        if not (_inside(path) and path.exists()):
            broken.append(target)
    assert not broken, f"{doc.relative_to(REPO)}: links to files not in the repository: {broken}"


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(REPO)))
def test_repository_paths_named_in_the_text_exist(doc):
    missing = sorted({path for path in _repo_paths(doc) if not _exists(path)})
    assert not missing, f"{doc.relative_to(REPO)}: names files the repository does not hold: {missing}"


def test_the_new_docs_are_linked_from_the_readme_and_the_model_notes():
    readme = _links(REPO / "README.md")
    assert "docs/method.md" in readme and "docs/interfaces.md" in readme
    assert "method.md" in _links(REPO / "docs" / "model.md")


def test_nothing_names_notes_outside_the_repository():
    roots = [REPO / "README.md", REPO / "pyproject.toml"] + [
        p for folder in ("docs", "hrftc_gen", "templates", "tests", "generated")
        for p in (REPO / folder).rglob("*") if p.is_file() and "__pycache__" not in p.parts]
    found = []
    for path in roots:
        if path.suffix in (".png", ".pyc", ".so", ".o", ".a") or path == Path(__file__).resolve():
            continue
        text = path.read_text(encoding="utf-8", errors="replace")
        found += [f"{path.relative_to(REPO)}: {name}" for name in FOREIGN if name in text]
    assert not found, found


def test_the_checks_catch_what_they_are_for(tmp_path):
    """The parsers find a broken link, a missing path, a glob without a match and a link out of
    the repository, and accept what exists (so the tests above are not vacuous)."""
    doc = REPO / "docs" / "_probe.md"
    text = ("[ok](method.md) [gone](no-such.md) [out](../../x.md) [web](https://example.org)\n"
            "`hrftc_gen/symbolic/model.py`, `hrftc_gen/no_such.py`, hrftc_gen/campaigns/generalisation*.toml"
            " and `generated/hrftc_nothing*.{c,inc}`; `hrftc_<group>.c`.\n")
    links = LINK.findall(text)
    assert links == ["method.md", "no-such.md", "../../x.md", "https://example.org"]
    resolved = [(doc.parent / t).resolve() for t in links[:3]]
    assert [(_inside(p) and p.exists()) for p in resolved] == [True, False, False]
    paths = [m.group(0).rstrip(".,:;") for m in REPO_PATH.finditer(LINK.sub(" ", text))]
    assert [p for p in paths if "<" not in p] == [
        "hrftc_gen/symbolic/model.py", "hrftc_gen/no_such.py", "hrftc_gen/campaigns/generalisation*.toml",
        "generated/hrftc_nothing*.{c,inc}"]
    assert [_exists(p) for p in paths[:4]] == [True, False, True, False]
