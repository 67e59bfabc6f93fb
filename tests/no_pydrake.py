"""A fresh interpreter that cannot import pydrake (or another module), as on a gateway board.

``prologue(*modules)`` is the start of a ``python -c`` script: a meta-path finder that raises
ImportError for each named module and its submodules and records every attempt; at exit it
writes them to stderr as one line ``BLOCKED_ATTEMPTS=a,b``, so an import that some code catches
and survives still fails ``assert_none_attempted``. ``run(code, *args)`` runs prologue + code.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap

from repo_files import REPO

ATTEMPTS = "BLOCKED_ATTEMPTS="

_PROLOGUE = textwrap.dedent("""
    import atexit as _atexit, importlib.abc as _abc, sys as _sys
    _blocked, _attempts = {modules!r}, []

    class _Block(_abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            top = name.split(".")[0]
            if top in _blocked:
                _attempts.append(name)
                raise ImportError(f"{{top}} is blocked in this test ({{name}})")
            return None

    _sys.meta_path.insert(0, _Block())
    _atexit.register(lambda: _sys.stderr.write({attempts!r} + ",".join(_attempts) + "\\n"))
""")


def prologue(*modules: str) -> str:
    """Script text that blocks ``modules`` (default pydrake) for the rest of the script."""
    return _PROLOGUE.format(modules=tuple(modules or ("pydrake",)), attempts=ATTEMPTS)


def attempts(stderr: str) -> list[str]:
    """The blocked imports the script attempted, from its stderr (AssertionError if unreported)."""
    lines = [line for line in stderr.splitlines() if line.startswith(ATTEMPTS)]
    assert len(lines) == 1, f"no {ATTEMPTS} line (did the script die?):\n{stderr}"
    rest = lines[0][len(ATTEMPTS) :]
    return rest.split(",") if rest else []


def assert_none_attempted(stderr: str) -> None:
    tried = attempts(stderr)
    assert tried == [], f"blocked import attempted: {tried}\n{stderr}"


def run(
    code: str,
    *args: object,
    modules: tuple[str, ...] = ("pydrake",),
    cwd: object = REPO,
    env: dict[str, str] | None = None,
    timeout: float = 120,
    check_attempts: bool = True,
) -> subprocess.CompletedProcess:
    """Runs ``code`` (dedented) after the blocker in a fresh interpreter; by default also asserts
    that it attempted none of the blocked imports."""
    proc = subprocess.run(
        [sys.executable, "-c", prologue(*modules) + textwrap.dedent(code), *map(str, args)],
        cwd=str(cwd),
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    if check_attempts:
        assert_none_attempted(proc.stderr)
    return proc
