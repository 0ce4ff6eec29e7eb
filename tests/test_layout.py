"""docs/layout.md lists every file of pipelines/, sql/, schemas/, trajmodel/, bench/ and tests/ with a role, and
lists no file that is not there: the layout tree cannot go stale."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FOLDERS = ("pipelines", "sql", "schemas", "trajmodel", "bench", "tests")
IGNORED = re.compile(r"(^|/)(__pycache__|\.[^/]*)(/|$)|\.pyc$")
"""Outside a git checkout: build and tool output, never part of the layout (caches and hidden files)."""


def listed(text: str) -> dict[str, str]:
    """{path: role} of every entry of the tree in the first ```text block: two spaces of indent per level, a
    folder ends with '/', a role follows its name after at least two spaces."""
    block = text.split("```text\n", 1)[1].split("\n```", 1)[0]
    entries, parents = {}, []
    for number, line in enumerate(block.splitlines(), start=1):
        indent = len(line) - len(line.lstrip(" "))
        name, _, role = line.strip().partition("  ")
        assert indent % 2 == 0 and indent // 2 <= len(parents), f"docs/layout.md tree line {number}: {line!r}"
        parents = parents[: indent // 2]
        path = "/".join([*parents, name.rstrip("/")])
        if name.endswith("/"):
            parents.append(name.rstrip("/"))
        key = path + ("/" if name.endswith("/") else "")
        assert key not in entries, f"docs/layout.md tree line {number}: {key} is listed twice"
        entries[key] = role.strip()
    return entries


def project_files() -> set[str]:
    """The files of :data:`FOLDERS` that belong to the project: those git tracks in a checkout (a bench's or a
    test's stray output is not part of the layout), else every file but caches and hidden ones."""
    try:
        listed = subprocess.run(["git", "-C", str(REPO), "ls-files", "-z", "--", *FOLDERS], capture_output=True,
                                check=True).stdout.decode().split("\0")
    except (OSError, subprocess.CalledProcessError):
        listed = None
    if listed is not None:
        return {name for name in listed if name and (REPO / name).is_file()}
    return {str(p.relative_to(REPO)) for folder in FOLDERS for p in (REPO / folder).rglob("*")
            if p.is_file() and not IGNORED.search(str(p.relative_to(REPO)))}


def test_the_layout_lists_every_file_once_with_a_role_and_nothing_else():
    entries = listed((REPO / "docs" / "layout.md").read_text())
    files = {path: role for path, role in entries.items() if not path.endswith("/")}
    assert sorted(p.split("/")[0] for p in entries if p.count("/") == 1 and p.endswith("/")) == sorted(FOLDERS)
    present = project_files()
    assert sorted(present - set(files)) == [], "files missing from docs/layout.md"
    assert sorted(set(files) - present) == [], "docs/layout.md lists files that do not exist"
    assert [p for p, role in files.items() if not role] == [], "entries of docs/layout.md without a role"
