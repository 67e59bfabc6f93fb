"""Module docstrings say the module's job and contract briefly: at most 15 lines in every module
of the four packages, bench/ and tests/ (history and measurements belong in docs/)."""

import ast
from pathlib import Path

from repo_files import REPO

PACKAGES = ("analysis", "can_bridge", "drake_systems", "pals_cli", "bench", "tests")
MAX_LINES = 15


def docstring_lines(source: str) -> int:
    doc = ast.get_docstring(ast.parse(source), clean=False)
    return 0 if doc is None else len(doc.rstrip().splitlines())


def test_the_count_is_of_the_module_docstring_only():
    assert docstring_lines('"""one\n\ntwo"""\n\ndef f():\n    """a\nb\nc\nd"""\n') == 3
    assert docstring_lines("x = 1\n") == 0


def test_every_module_docstring_is_at_most_15_lines():
    long = []
    for package in PACKAGES:
        for path in sorted((REPO / package).rglob("*.py")):
            n = docstring_lines(path.read_text(encoding="utf-8"))
            if n > MAX_LINES:
                long.append(f"{Path(path).relative_to(REPO)}: {n} lines")
    assert not long, "module docstrings over 15 lines:\n" + "\n".join(long)
