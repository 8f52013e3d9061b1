"""The repository is self-contained: no tracked file cites a document it does not hold.

Every ``NAME.md`` a tracked text file mentions must be a tracked file, taken from the
repository's root, from the citing file's folder, or (for the installed copy) from under
/opt/pendctl/. The names of documents that lived outside the repository, and the
``../shared`` folder they lived in, may not appear at all.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path, PurePosixPath

ROOT = Path(__file__).resolve().parent.parent
SELF = PurePosixPath("tests") / Path(__file__).name
CITE = re.compile(r"(?<![\w/.-])((?:[a-z]+://)?[\w][\w./-]*\.md)\b", re.IGNORECASE)
INSTALLED = ("file:///opt/pendctl/", "/opt/pendctl/")
# the words are split so that this file does not match itself
# (a bare name: docs/hardware.md is the repository's own)
GONE = re.compile(r"(?<![\w/.-])(?:HARDWARE|HIL)\.md|\.\./" + "shared")


def tracked() -> list[str]:
    out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True)
    return [p for p in out.stdout.decode().split("\0") if p]


def texts():
    for rel in tracked():
        path = ROOT / rel
        if not path.is_file():
            continue  # deleted in the worktree, not yet committed
        try:
            yield PurePosixPath(rel), path.read_text(encoding="utf-8")
        except (UnicodeDecodeError, OSError):
            continue  # binary (figures)


def resolves(name: str, citer: PurePosixPath, files: set[str]) -> bool:
    if re.match(r"https?://", name):
        return True  # the web is not the repository's to hold
    for prefix in INSTALLED:
        if name.startswith(prefix):
            name = name[len(prefix):]
    candidates = (PurePosixPath(name), citer.parent / name)
    for c in candidates:
        norm = PurePosixPath(*[p for p in c.parts if p != "."])
        parts: list[str] = []
        for p in norm.parts:
            if p == ".." and parts:
                parts.pop()
            else:
                parts.append(p)
        if "/".join(parts) in files:
            return True
    return False


def test_every_cited_markdown_file_is_in_the_repository():
    files = set(tracked())
    missing = []
    for rel, text in texts():
        if rel == SELF:
            continue
        for n, line in enumerate(text.splitlines(), 1):
            for m in CITE.finditer(line):
                if not resolves(m.group(1), rel, files):
                    missing.append(f"{rel}:{n}: {m.group(1)}")
    assert not missing, "cites a file the repository does not hold:\n" + "\n".join(missing)


def test_no_mention_of_documents_outside_the_repository():
    found = []
    for rel, text in texts():
        if rel == SELF:
            continue
        for n, line in enumerate(text.splitlines(), 1):
            found += [f"{rel}:{n}: {m.group(0)}" for m in GONE.finditer(line)]
    assert not found, "\n".join(found)


def test_the_hardware_notes_exist_and_cover_what_the_code_cites():
    text = (ROOT / "docs" / "hardware.md").read_text()
    for heading in ("## Register map", "## A/D", "## D/A", "## The valve's null",
                    "## Port I/O: /dev/port", "## Port I/O: the serial bridge", "## Timing",
                    "## Stability-margin conventions"):
        assert heading in text, heading


def test_the_checkers_catch_a_missing_citation():
    files = {"README.md", "docs/hardware.md", "tools/mutation/equivalents.md"}
    assert resolves("docs/hardware.md", PurePosixPath("drivers/pcl812/card.py"), files)
    assert resolves("equivalents.md", PurePosixPath("tools/mutation/run.py"), files)
    assert resolves("file:///opt/pendctl/README.md", PurePosixPath("systemd/x.service"), files)
    assert not resolves("docs/nothere.md", PurePosixPath("README.md"), files)
    assert not resolves("HARD" + "WARE.md", PurePosixPath("drivers/x.py"), files)
    assert GONE.search("see HARD" + "WARE.md") and GONE.search("(HIL" + ".md)")
    assert GONE.search("../" + "shared/x") and not GONE.search("see docs/hardware.md")
