"""A clone stands on its own: README is a short front door, every link in README and docs/
resolves inside the repository, and no tracked file sends its reader outside the checkout.

Fast: it reads files and asks git once for the list of tracked files.
"""

import re
import subprocess
from functools import lru_cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCUMENTS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
README_MAX_LINES = 150

# [text](target "title") and ![alt](target); the target up to the first space or ")".
LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
FENCE = re.compile(r"^(```|~~~).*?^\1", re.S | re.M)
INLINE_CODE = re.compile(r"`[^`\n]*`")
HEADING = re.compile(r"^#{1,6}\s+(.+?)\s*#*\s*$", re.M)
URL = re.compile(r"\b[a-z][a-z0-9+.-]*://\S+", re.I)
# Paths outside any checkout. Each pattern is spelled so that it does not match its own text.
OUTSIDE = {
    "the work folder beside the checkout": re.compile(r"/wor[k]/"),
    "a home folder": re.compile(r"/hom[e]/[^/\s]+|/roo[t]/|/User[s]/[^/\s]+"),
}
CLIMB = re.compile(r"(?<![\w./\\])((?:\.\.[/])+[\w.@+-][\w./@+-]*)")
MARKDOWN_NAME = re.compile(r"(?<![\w./\\-])((?:\.{1,2}/)*[\w-][\w./-]*\.md)\b")


@lru_cache(maxsize=None)
def repository_files() -> frozenset[str]:
    """Files a clone holds: tracked ones, and new ones git would commit (not ignored)."""
    try:
        out = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                             cwd=ROOT, capture_output=True, text=True, timeout=60, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout: the repository's file list is unknown")
    return frozenset(name for name in out.split("\0") if name and (ROOT / name).is_file())


def in_repository(path: Path) -> bool:
    """A file or folder of the repository (a folder: one that holds a repository file)."""
    try:
        rel = path.resolve().relative_to(ROOT).as_posix()
    except ValueError:
        return False
    files = repository_files()
    return rel in files or any(name.startswith(rel + "/") for name in files) or rel == "."


@lru_cache(maxsize=None)
def text_files() -> dict[str, str]:
    """Every repository file that is text (binary files, e.g. MCAP and PNG, are left out)."""
    texts = {}
    for name in sorted(repository_files()):
        data = (ROOT / name).read_bytes()
        if b"\0" in data[:8192]:
            continue
        try:
            texts[name] = data.decode("utf-8")
        except UnicodeDecodeError:
            continue
    return texts


def prose(markdown: str) -> str:
    """Markdown without its code: fenced blocks and inline code hold commands, not links."""
    return INLINE_CODE.sub("", FENCE.sub("", markdown))


def anchors(markdown: str) -> set[str]:
    """The anchors GitHub gives a document's headings: lower case, punctuation dropped,
    spaces to hyphens, a repeated heading suffixed -1, -2, ..."""
    seen: dict[str, int] = {}
    for heading in HEADING.findall(FENCE.sub("", markdown)):
        text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link in a heading: its text
        slug = re.sub(r"[^\w\- ]", "", text.lower()).replace(" ", "-")
        seen[slug] = seen.get(slug, -1) + 1
        if seen[slug]:
            seen[f"{slug}-{seen[slug]}"] = 0
    return set(seen)


def broken_links(document: Path, text: str | None = None) -> list[str]:
    """The relative links and images of ``document`` (or of ``text`` read as if it were that
    document) that name no repository file, or no heading of the document they name."""
    text = document.read_text() if text is None else text
    broken = []
    for target in LINK.findall(prose(text)):
        if URL.match(target) or target.startswith("mailto:"):
            continue
        path, _, anchor = target.partition("#")
        resolved = (document.parent / path).resolve() if path else document
        if not in_repository(resolved):
            broken.append(f"{target}: no such file in the repository")
        elif anchor and resolved.suffix == ".md" and anchor not in anchors(
                resolved.read_text() if path else text):
            broken.append(f"{target}: no heading #{anchor} in {resolved.relative_to(ROOT)}")
    return broken


def _climbs_out(name: str, text: str) -> list[str]:
    """Relative paths with ``..`` in ``name`` that leave the repository or name nothing in it,
    read from the file's own folder."""
    folder = (ROOT / name).parent
    return [path for path in CLIMB.findall(URL.sub("", text)) if not in_repository(folder / path.rstrip(".,;:)"))]


def test_readme_is_a_front_door():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= README_MAX_LINES, f"README.md has {len(lines)} lines, at most {README_MAX_LINES}"


@pytest.mark.parametrize("document", DOCUMENTS, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_link_resolves(document):
    assert broken_links(document) == []


# The checkers' own samples are spelled in pieces, so that this file does not hold them.
UP = ".." + "/"


def test_the_checkers_find_what_is_broken_and_only_that():
    index = ROOT / "docs" / "README.md"
    sample = (f"# Two words\n[a]({UP}README.md) [b](missing.txt) [c]({UP}README.md#no-such-heading) "
              f"[d]({UP}{UP}outside.txt) `[e](in-code.txt)` [f](https://example.org/x.txt) ![g](rerun.png) "
              f"[h](#two-words) [i](#elsewhere)\n")
    assert broken_links(index, sample) == [
        "missing.txt: no such file in the repository",
        f"{UP}README.md#no-such-heading: no heading #no-such-heading in README.md",
        f"{UP}{UP}outside.txt: no such file in the repository",
        "#elsewhere: no heading #elsewhere in docs/README.md"]
    assert anchors("# A\n# A\n## `x.py`: it, too\n```\n# not a heading\n```\n") == {"a", "a-1", "xpy-it-too"}
    assert _climbs_out("test/x.py", f"{UP}{UP}etc .{UP}short a/{UP}b {UP}test/conftest.py {UP}nothing") == [
        f"{UP}{UP}etc", f"{UP}nothing"]
    samples = ("/" + "work/x", "/" + "home/me/x", "x/" + "work/")
    assert [[bool(p.search(s)) for s in samples] for p in OUTSIDE.values()] == [[True, False, True], [False, True, False]]


def test_no_tracked_file_names_a_path_outside_the_repository():
    offences = []
    for name, text in text_files().items():
        for what, pattern in OUTSIDE.items():
            offences += [f"{name}: {m.group(0)} ({what})" for m in pattern.finditer(text)]
        offences += [f"{name}: {path} (climbs out of the repository or names nothing in it)"
                     for path in _climbs_out(name, text)]
    assert offences == []


def test_every_markdown_document_named_is_in_the_repository():
    """A file that cites a Markdown document (``docs/model.md §7``) cites one a clone has:
    read from the file's folder or from the repository root."""
    missing = []
    for name, text in text_files().items():
        folder = (ROOT / name).parent
        for cited in set(MARKDOWN_NAME.findall(URL.sub("", text))):
            if not (in_repository(folder / cited) or in_repository(ROOT / cited)):
                missing.append(f"{name}: {cited}")
    assert sorted(missing) == []
