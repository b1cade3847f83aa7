"""Every relative link and every repository path the documents name exists.

Reads README.md and docs/*.md, nothing else (no process, no network), and checks:

- every markdown link or image ``[text](target)`` outside code: the target, resolved against
  the folder of the file that holds it (as GitHub resolves it), exists; ``http(s)://`` and
  ``mailto:`` targets are left alone;
- every inline code span that reads as a path in the repository (it holds a ``/``, ends in
  .md, .py, .toml, .json or .png, and holds no space, ``*`` or ``<``): the path exists
  against the file's folder or the repository root;
- an ``#anchor``, alone or after a markdown file, names a heading of that file, by GitHub's
  slug (lowercase, spaces to ``-``, punctuation but ``-`` and ``_`` dropped, ``-1``, ``-2``
  for repeats).

One failure lists every broken target with its file and line.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCUMENTS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
PATH_EXTENSIONS = (".md", ".py", ".toml", ".json", ".png")

# Code spans that read as repository paths but name a file a run writes, not one in the repository.
USER_PATHS = {
    "LOG/mission.toml",  # `tiltswarm up --gs-processes K` writes it into the run's log folder LOG
    "out/robustness/robustness.json",  # `tiltswarm robustness --out out/robustness` writes it
    "bench/results/reliability.json",  # `python3 bench/reliability.py` writes it (git-ignored)
}

FENCE = re.compile(r"^ {0,3}(```|~~~)")
HEADING = re.compile(r"^ {0,3}(#{1,6})\s+(.*?)\s*#*\s*$")
CODE_SPAN = re.compile(r"(`+)(.+?)\1")
LINK = re.compile(r"\[(?:[^\[\]]|\[[^\[\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
EXTERNAL = ("http://", "https://", "mailto:")


def _prose_lines(path: Path):
    """(line number, text) of every line outside fenced code blocks."""
    fenced = False
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if FENCE.match(line):
            fenced = not fenced
            continue
        if not fenced:
            yield number, line


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: code marks and link targets gone, then the slug rule."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading).replace("`", "")
    return re.sub(r"[^\w\- ]", "", text.strip().lower()).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """Every heading anchor of a markdown file, repeats numbered as GitHub numbers them."""
    seen: dict[str, int] = {}
    found = set()
    for _, line in _prose_lines(path):
        m = HEADING.match(line)
        if not m:
            continue
        base = slug(m.group(2))
        n = seen.get(base, 0)
        seen[base] = n + 1
        found.add(base if n == 0 else f"{base}-{n}")
    return found


def _looks_like_repo_path(span: str) -> bool:
    return (
        "/" in span
        and span.endswith(PATH_EXTENSIONS)
        and not any(c in span for c in " *<")
        and not span.startswith(("/", "~"))
        and not span.startswith(EXTERNAL)
    )


def _references(path: Path):
    """(line, target, kind) of every link and repository path in one document."""
    for number, line in _prose_lines(path):
        for m in CODE_SPAN.finditer(line):
            span = m.group(2).strip()
            if _looks_like_repo_path(span) and span not in USER_PATHS:
                yield number, span, "path"
        for m in LINK.finditer(CODE_SPAN.sub(lambda c: " " * len(c.group(0)), line)):
            target = m.group(1)
            if not target.startswith(EXTERNAL):
                yield number, target, "link"


def _problem(doc: Path, target: str, kind: str, cache: dict[Path, set[str]]) -> str | None:
    file_part, _, anchor = target.partition("#")
    if not file_part:
        where = doc
    else:
        bases = [doc.parent] if kind == "link" else [doc.parent, ROOT]
        where = next((b / file_part for b in bases if (b / file_part).exists()), None)
        if where is None:
            tried = " or ".join(
                dict.fromkeys(str((b / file_part).relative_to(ROOT)) for b in bases)
            )
            return f"no such file: {tried}"
    if anchor and where.suffix == ".md":
        if where not in cache:
            cache[where] = anchors(where)
        if anchor not in cache[where]:
            return f"no heading '#{anchor}' in {where.relative_to(ROOT)}"
    return None


def broken_references() -> list[str]:
    cache: dict[Path, set[str]] = {}
    broken = []
    for doc in DOCUMENTS:
        for number, target, kind in _references(doc):
            problem = _problem(doc, target, kind, cache)
            if problem:
                broken.append(f"{doc.relative_to(ROOT)}:{number}: {kind} `{target}`: {problem}")
    return broken


def test_slug_follows_github():
    assert (
        slug("Scale: swarms beyond six (`bench/scale.py`)")
        == "scale-swarms-beyond-six-benchscalepy"
    )
    assert slug("6. The lease: what 1 s means for a lost agent") == (
        "6-the-lease-what-1-s-means-for-a-lost-agent"
    )
    assert slug("Modes (`HEARTBEAT.custom_mode`)") == "modes-heartbeatcustom_mode"


def test_every_link_and_repository_path_in_the_documents_exists():
    broken = broken_references()
    if broken:
        pytest.fail(
            f"{len(broken)} broken link(s) or path(s):\n" + "\n".join(broken), pytrace=False
        )
