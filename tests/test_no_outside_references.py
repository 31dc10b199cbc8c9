"""No file in the repository points at a document a clone does not have: the design is
docs/design.md, and the history of a change is in the git log, not in "SPEC §3" or "issue 17"."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# The design document outside the repo ("SPEC", "SPEC §N") and the tracker's numbers ("issue 17",
# "Issue 23, item 7"). Words like "issues" without a number are fine.
OUTSIDE = re.compile(r"\bSPEC\b|\b[Ii]ssues? \d+")

# Paths being rewritten by other work at the time this test was written; their references are to
# be pointed at docs/design.md (the mapping is in the closing note of that change) and the path
# removed from this list. The list must end empty.
NOT_YET_DONE: tuple[str, ...] = ()
# This file names the patterns it looks for.
SELF = Path(__file__).relative_to(ROOT).as_posix()


def _repo_files() -> list[str]:
    out = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                         capture_output=True, text=True, check=True).stdout
    return sorted(p for p in out.splitlines() if (ROOT / p).is_file())


def _hits(paths: list[str]) -> list[str]:
    found = []
    for rel in paths:
        try:
            text = (ROOT / rel).read_text(encoding="utf-8")
        except (UnicodeDecodeError, OSError):
            continue  # binary (ONNX, HDF5, PNG): no prose
        for n, line in enumerate(text.splitlines(), 1):
            if m := OUTSIDE.search(line):
                found.append(f"{rel}:{n}: {m.group(0)!r} in {line.strip()[:120]}")
    return found


def test_no_file_points_at_a_document_outside_the_repo():
    files = [p for p in _repo_files() if p != SELF and not p.startswith(NOT_YET_DONE)]
    assert len(files) > 100  # not vacuous: the tree was read
    hits = _hits(files)
    assert not hits, "point these at docs/design.md (or the docs/ page that holds it), or drop the history:\n" + "\n".join(hits)


def test_the_check_sees_both_kinds_of_reference(tmp_path):
    assert OUTSIDE.search("plan search (SPEC §3)") and OUTSIDE.search("# Issue 23, item 7: dropout")
    assert OUTSIDE.search("the first SPEC's layout") and OUTSIDE.search("(issues 13 and 14)")
    assert not OUTSIDE.search("known issues with the store") and not OUTSIDE.search("a SPECIFIC case")


def test_the_design_is_linked_from_the_readme():
    readme = (ROOT / "README.md").read_text()
    assert "docs/design.md" in readme and (ROOT / "docs" / "design.md").is_file()
