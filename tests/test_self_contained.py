"""The repository is self-contained: no tracked code, test, bench or CI script reads outside it.

A clone in an empty folder has nothing beside it, so every fixture lives under tests/files/ and
every path is built from inside the checkout. Python files are read as syntax trees: a path
expression rooted at ``__file__`` (``.parent``, ``.parents[k]``, ``/ ".."``, ``os.path.dirname``,
``os.path.join``) must not climb above the repository root, and no string names a local absolute
path or the ``shared/`` folder that sat beside the repository. Shell scripts and the docs are
checked by pattern, and no tracked text file (docstrings, comments, the DBC and EDS included)
points at that folder: the schema a file refers to is the copy in tests/files/. No tracked text
names an issue by number: a reader of the repository has no tracker, so a text says what it means.
No test may skip because a file is missing.
"""

from __future__ import annotations

import ast
import os
import re
import subprocess
from pathlib import Path, PurePosixPath

import pytest
from repo_files import CAN_SCHEMA, FILES, REPO, SAMPLE_LOG, SAMPLE_README

# absolute paths of one machine (a home, a work area) and the folder beside the old checkout
LOCAL_PATH = re.compile(
    r"(^|[\s\"'`=(])(/work/|/home/|/root/|/Users/|/mnt/)|\.\./shared\b|"
    r"(^|[/\"'`\s(\[])shared/(samples|spec|paper)/"
)
# an issue named by number ("issue N", "issues N/M", "Issue #N", "issue-N", "test_issue_N", "#N" on
# its own, "PR N", "gh-N").
# Not matched: a CAN frame in candump form (181#2700..., "0x701#00": the "#" follows a hex digit),
# a Markdown heading ("# Title"), and a link into an upstream project's tracker (".../issues/N").
ISSUE_NUMBER = re.compile(
    r"(?i:(?<![a-z])(?:issues?|tickets?|pull[ _-]requests?)(?![a-z]))[ \t_-]*#?[ \t]*\d+|"
    r"\bPRs?[ \t]*#?[ \t]*\d+|(?:^|(?<=[\s(\[,;]))#\d+\b|(?i:\bgh-\d+\b)"
)
# a shell script climbing out of its directory twice (.ci/.. is the root, .ci/../.. is not)
SHELL_ESCAPE = re.compile(r"\.\./\.\.")
# untracked or generated trees a walk of a copy without .git must not read
NOT_SOURCE = {
    ".git",
    "__pycache__",
    ".venv",
    "venv",
    "build",
    ".pytest_cache",
    ".hypothesis",
    ".pals-cache",
    "out",
    "corpus",
    "node_modules",
}


def tracked_files() -> list[PurePosixPath]:
    """The repository's files: git's list in a checkout, else a walk (a copy without .git)."""
    if (REPO / ".git").exists():
        out = subprocess.run(
            ["git", "-C", str(REPO), "ls-files", "-z"], capture_output=True, check=True
        ).stdout
        return sorted(PurePosixPath(p) for p in out.decode().split("\0") if p)
    found = []
    for root, dirs, files in os.walk(REPO):
        dirs[:] = [d for d in dirs if d not in NOT_SOURCE and not d.endswith(".egg-info")]
        found += [PurePosixPath(Path(root, f).relative_to(REPO).as_posix()) for f in files]
    return sorted(found)


# ----------------------------------------------------------------------------- the checker

_PATH_CALLS = {
    "Path",
    "PurePath",
    "PosixPath",
    "abspath",
    "realpath",
    "normpath",
    "resolve",
    "absolute",
    "expanduser",
    "fspath",
    "str",
}


def _steps(text: str) -> list[int]:
    """Height changes of joining a relative path string: +1 per "..", -1 per other part."""
    return [1 if part == ".." else -1 for part in text.split("/") if part not in ("", ".")]


class _Climb(ast.NodeVisitor):
    """Finds path expressions rooted at ``__file__`` that climb above the repository root.

    Heights are counted in directories above the file: ``Path(__file__).parent`` is 1; the root
    of a file at ``a/b/c.py`` is at height 3 (the number of parts of its relative path).
    """

    def __init__(self, root_height: int):
        self.root_height = root_height
        self.names: dict[str, int] = {}  # module-level names bound to a path under __file__
        self.escapes: list[tuple[int, str]] = []

    def height(self, node: ast.AST) -> int | None:
        """Height of ``node`` above the file, or None when it is not a path from ``__file__``."""
        if isinstance(node, ast.Name):
            return 0 if node.id == "__file__" else self.names.get(node.id)
        if isinstance(node, ast.Attribute) and node.attr == "parent":
            h = self.height(node.value)
            return None if h is None else self.check(h + 1, node)
        if (
            isinstance(node, ast.Subscript)
            and isinstance(node.value, ast.Attribute)
            and node.value.attr == "parents"
            and isinstance(node.slice, ast.Constant)
        ):
            h = self.height(node.value.value)
            return None if h is None else self.check(h + int(node.slice.value) + 1, node)
        if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Div):
            h = self.height(node.left)
            if (
                h is not None
                and isinstance(node.right, ast.Constant)
                and isinstance(node.right.value, str)
            ):
                return self.walk(h, node.right.value, node)
            return None if h is None else h - 1  # joined with a name: somewhere below
        if isinstance(node, ast.Call):
            fn = node.func
            name = fn.attr if isinstance(fn, ast.Attribute) else getattr(fn, "id", None)
            if name in ("resolve", "absolute", "expanduser") and isinstance(fn, ast.Attribute):
                return self.height(fn.value)
            if name == "dirname" and node.args:
                h = self.height(node.args[0])
                return None if h is None else self.check(h + 1, node)
            if name == "join" and node.args:
                h = self.height(node.args[0])
                for arg in node.args[1:]:
                    if h is None:
                        break
                    if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
                        h = self.walk(h, arg.value, node)
                    else:
                        h -= 1
                return h
            if name in _PATH_CALLS and node.args:
                return self.height(node.args[0])
        return None

    def walk(self, h: int, text: str, node: ast.AST) -> int:
        for step in _steps(text):
            h = self.check(h + step, node)
        return h

    def check(self, h: int, node: ast.AST) -> int:
        if h > self.root_height:
            self.escapes.append((node.lineno, ast.unparse(node)))
        return h

    def visit_Assign(self, node: ast.Assign) -> None:
        h = self.height(node.value)
        if h is not None:
            for target in node.targets:
                if isinstance(target, ast.Name):
                    self.names[target.id] = h
        self.generic_visit(node)

    def generic_visit(self, node: ast.AST) -> None:
        if isinstance(node, ast.expr) and not isinstance(node, ast.Name):
            self.height(node)  # records escapes; sub-expressions are visited below
        super().generic_visit(node)


def _docstrings(tree: ast.AST) -> set[int]:
    ids = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if (
                body
                and isinstance(body[0], ast.Expr)
                and isinstance(body[0].value, ast.Constant)
                and isinstance(body[0].value.value, str)
            ):
                ids.add(id(body[0].value))
    return ids


def python_problems(source: str, relpath: str) -> list[str]:
    """Every place of a Python file that reaches outside the repository (empty when none)."""
    tree = ast.parse(source)
    climb = _Climb(root_height=len(PurePosixPath(relpath).parts))
    climb.visit(tree)
    problems = [
        f"{relpath}:{line}: {expr} climbs above the repository root"
        for line, expr in sorted(set(climb.escapes))
    ]
    docs = _docstrings(tree)  # docstrings may name documents; code strings may not name paths
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs:
            for line in node.value.splitlines() or [""]:
                if LOCAL_PATH.search(line):
                    problems.append(
                        f"{relpath}:{node.lineno}: names a path outside the "
                        f"repository: {line.strip()[:120]!r}"
                    )
    return problems


def text_problems(text: str, relpath: str, *, shell: bool) -> list[str]:
    problems = []
    for n, line in enumerate(text.splitlines(), 1):
        if LOCAL_PATH.search(line) or (shell and SHELL_ESCAPE.search(line)):
            problems.append(
                f"{relpath}:{n}: names a path outside the repository: {line.strip()[:120]!r}"
            )
    return problems


def issue_problems(text: str, relpath: str) -> list[str]:
    """Every line of a text that names an issue by its number (empty when none)."""
    return [
        f"{relpath}:{n}: names an issue by number: {line.strip()[:120]!r}"
        for n, line in enumerate(text.splitlines(), 1)
        if ISSUE_NUMBER.search(line)
    ]


def _skip_on_missing_file(source: str, relpath: str) -> list[str]:
    """Tests that skip when a file is absent (a fixture must be in the repository instead)."""
    tree = ast.parse(source)

    def asks_for_a_file(node: ast.AST) -> bool:
        return any(
            isinstance(n, ast.Call)
            and (getattr(n.func, "attr", None) or getattr(n.func, "id", None))
            in ("exists", "is_file", "isfile", "isdir", "is_dir")
            for n in ast.walk(node)
        )

    def is_skip(node: ast.AST) -> bool:
        return isinstance(node, ast.Call) and getattr(node.func, "attr", None) in ("skip", "skipif")

    found = []
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.If)
            and asks_for_a_file(node.test)
            and any(is_skip(n) for stmt in node.body for n in ast.walk(stmt))
        ):
            found.append(f"{relpath}:{node.lineno}: skips when a file is missing")
        if (
            is_skip(node)
            and getattr(node.func, "attr", None) == "skipif"
            and node.args
            and asks_for_a_file(node.args[0])
        ):
            found.append(f"{relpath}:{node.lineno}: skipif on a missing file")
        if isinstance(node, ast.IfExp) and asks_for_a_file(
            node.test
        ):  # parametrize(... if x.exists() else [])
            found.append(f"{relpath}:{node.lineno}: test cases depend on a file existing")
    return found


# ------------------------------------------------------------------- the repository itself


def text_files() -> list[tuple[PurePosixPath, str]]:
    """Every tracked file that is text (UTF-8 without NUL bytes), with its content."""
    found = []
    for p in tracked_files():
        data = (REPO / p).read_bytes()
        if b"\0" not in data:
            try:
                found.append((p, data.decode("utf-8")))
            except UnicodeDecodeError:
                pass  # binary data (an MCAP, an MF4)
    return found


def _sources(kind: str) -> list[PurePosixPath]:
    files = tracked_files()
    if kind == "python":
        return [p for p in files if p.suffix == ".py"]
    if kind == "shell":
        return [p for p in files if p.parts[0] == ".ci" or p.suffix == ".sh"]
    return [p for p in files if p.suffix == ".md" and p.parts[:2] != ("tests", "files")]


def test_the_scan_sees_the_repository():
    files = {str(p) for p in tracked_files()}
    assert {
        "pyproject.toml",
        ".ci/run",
        "tests/test_self_contained.py",
        "can_bridge/pals_rig.dbc",
        "tests/files/rig-2hz-sample.log",
        "tests/files/can-schema.md",
    } <= files
    assert len(_sources("python")) > 50


def test_no_python_file_reaches_outside_the_repository():
    # this file is left out: its examples below are the forms it forbids
    problems = [
        p
        for f in _sources("python")
        if f != PurePosixPath("tests/test_self_contained.py")
        for p in python_problems((REPO / f).read_text(encoding="utf-8"), str(f))
    ]
    assert problems == []


def test_no_shell_script_reaches_outside_the_repository():
    problems = [
        p
        for f in _sources("shell")
        for p in text_problems((REPO / f).read_text(encoding="utf-8"), str(f), shell=True)
    ]
    assert problems == []


def test_the_docs_name_no_local_path_outside_the_repository():
    problems = [
        p
        for f in _sources("docs")
        for p in text_problems((REPO / f).read_text(encoding="utf-8"), str(f), shell=False)
    ]
    assert problems == []


def test_no_text_file_points_outside_the_repository():
    """Docstrings, comments, the DBC's and the EDS's descriptions too (the in-repo schema is
    tests/files/can-schema.md); this file is left out: its examples are the forms it forbids."""
    problems = [
        p
        for f, text in text_files()
        if f != PurePosixPath("tests/test_self_contained.py")
        for p in text_problems(text, str(f), shell=False)
    ]
    assert problems == []


def test_no_text_file_names_an_issue_by_number():
    files = text_files()
    assert {
        "README.md",
        "pals_cli/table3.py",
        "can_bridge/pals_rig.dbc",
        "tests/test_self_contained.py",
    } <= {str(f) for f, _ in files}
    problems = [p for f, text in files for p in issue_problems(text, str(f))]
    assert problems == []


def test_no_test_skips_for_a_missing_file():
    problems = [
        p
        for f in _sources("python")
        if f.parts[0] == "tests"
        for p in _skip_on_missing_file((REPO / f).read_text(encoding="utf-8"), str(f))
    ]
    assert problems == []


def test_the_fixtures_are_in_the_repository():
    for path in (SAMPLE_LOG, SAMPLE_README, CAN_SCHEMA):
        assert path.is_file() and path.resolve().is_relative_to(REPO), path
        assert path.parent == FILES
    # the sample as its description gives it: 5100 candump -L frames
    lines = SAMPLE_LOG.read_text(encoding="ascii").splitlines()
    assert len(lines) == 5100 and "5100 frames" in SAMPLE_README.read_text(encoding="utf-8")
    assert all(re.fullmatch(r"\(\d+\.\d{6}\) \w+ [0-9A-F]{3}#[0-9A-F]*", ln) for ln in lines)


# --------------------------------------------------------- the checker catches what it must

#: the folder beside the repository, spelt so that a plain search for it finds the checker's
#: examples of what it refuses nowhere in this file
BESIDE = "sha" + "red"


@pytest.mark.parametrize(
    "relpath, line",
    [
        # the forms the tests and the bench used to read the sample beside the repository
        (
            "tests/test_x.py",
            f'S = Path(__file__).resolve().parents[2] / "{BESIDE}" / "samples" / "a.log"',
        ),
        (
            "tests/test_x.py",
            f'S = Path(__file__).resolve().parents[1] / ".." / "{BESIDE}" / "s.md"',
        ),
        ("bench/campaign.py", 'REPO = Path(__file__).resolve().parents[1]\nS = REPO.parent / "x"'),
        ("tests/test_x.py", 'S = os.path.join(os.path.dirname(__file__), "..", "..", "x")'),
        ("tests/test_x.py", "S = Path(__file__).parent.parent.parent"),
        ("tests/fuzz/lib.py", "REPO = Path(__file__).resolve().parents[3]"),
        ("tests/test_x.py", 'S = "/work/shared/samples/rig-2hz-sample.log"'),
        ("tests/test_x.py", f'open("../{BESIDE}/spec/can-schema.md")'),
        ("tests/fuzz/lib.py", 'ok = "/work/main/" in name'),
    ],
)
def test_the_checker_finds_a_path_outside(relpath, line):
    assert python_problems(line, relpath)


@pytest.mark.parametrize(
    "relpath, line",
    [
        ("tests/fuzz/fuzzlib.py", "REPO = Path(__file__).resolve().parents[2]"),
        ("tests/test_x.py", 'F = Path(__file__).parent.parent / "docs" / "layout.json"'),
        (
            "bench/bench_simulate.py",
            'sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))',
        ),
        (
            "tests/test_x.py",
            'REPO = Path(__file__).resolve().parents[1]\nS = REPO / "tests" / ".." / "x"',
        ),
        (
            "analysis/x.py",
            '"""Layout of the rig bus (shared/spec/can-schema.md)."""\nOPEN = "/dev/null"',
        ),
    ],
)
def test_the_checker_accepts_paths_inside(relpath, line):
    assert python_problems(line, relpath) == []


def test_the_checker_finds_shell_and_doc_escapes():
    assert text_problems('cd "$(dirname "$0")/../.."', ".ci/run", shell=True)
    assert text_problems(f"cp ../{BESIDE}/samples/x.log tests/files/", ".ci/run", shell=True)
    assert text_problems('cd "$(dirname "$0")/.."', ".ci/run", shell=True) == []
    assert text_problems("--json /work/notes/campaign_fuzz.json", "docs/x.md", shell=False)
    assert text_problems("--json bench/campaign_fuzz.json", "docs/x.md", shell=False) == []
    # the forms the DBC's and EDS's descriptions and the docstrings used for the schema
    assert text_problems(
        "CiA 402 (shared/spec/can-schema.md, schema version 1)", "x.eds", shell=False
    )
    assert text_problems("Derived signals (``shared/spec/can-schema.md``):", "x.py", shell=False)
    assert (
        text_problems("CiA 402 (tests/files/can-schema.md, schema version 1)", "x.eds", shell=False)
        == []
    )


# built at run time so that this file holds no issue number itself
@pytest.mark.parametrize(
    "line",
    [
        'lines.append(f"Goal (issue {n}): {{agree}} of 28 figures")',
        "# Table III: why the active columns miss (issue #{n}, last open goal)",
        '"""Disk full under a running bridge (Issue {n}): the control loop keeps its behaviour."""',
        "~4.4 m/s^2 at 2 Hz against the rig's 2.70 (issues {n}/4).",
        "as asammdf's author advises (python-can issue {n}29).",
        "fixed in #{n}, see also PR {n} and gh-{n}",
        "# the issue-{n} keys, plus how sure",
        "def test_issue_{n}_goal():",
    ],
)
def test_the_checker_finds_an_issue_number(line):
    assert issue_problems("first line\n" + line.format(n=6), "x.py") == [
        f"x.py:2: names an issue by number: {line.format(n=6).strip()!r}"
    ]


@pytest.mark.parametrize(
    "line",
    [
        "(1797000000.000120) vcan0 181#2700000000000200",
        '"drive process killed and restarted: boot-up 0x701#00 mid-run",',
        'lines.insert(10, after(9, "123#0102"))  # identifier outside the schema',
        "# Table III: why the active columns miss",
        "## 2 Hz harmonic road, 28 figures",
        "as asammdf's author advises (https://github.com/hardbyte/python-can/issues/1629)",
        "the issue of rail friction at 2 Hz, 514 N",
        "rig I/O TPDO1 with 8 bytes, not 7",
    ],
)
def test_the_checker_accepts_text_without_an_issue_number(line):
    assert issue_problems(line, "x.py") == []


@pytest.mark.parametrize(
    "source",
    [
        '@pytest.mark.skipif(not os.path.exists(SAMPLE), reason="x")\ndef test_a(): pass',
        'def test_a():\n    if not SAMPLE.exists():\n        pytest.skip("x")',
        '@pytest.mark.parametrize("f", rows(SPEC) if SPEC.exists() else [])\ndef test_a(f): pass',
    ],
)
def test_the_checker_finds_a_skip_on_a_missing_file(source):
    assert _skip_on_missing_file(source, "tests/test_x.py")


def test_the_campaign_document_names_paths_inside_the_repository_only():
    """bench/campaign.py writes its command line into docs/reliability.md."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("campaign_doc", REPO / "bench" / "campaign.py")
    campaign = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(campaign)
    assert campaign.shown_arg("/elsewhere/notes/campaign_fuzz.json") == "campaign_fuzz.json"
    assert campaign.shown_arg(f"--json={REPO}/docs/c.json") == "--json=docs/c.json"
    assert campaign.shown_arg(str(SAMPLE_LOG)) == "tests/files/rig-2hz-sample.log"
    assert campaign.shown_arg("--fuzz-inputs") == "--fuzz-inputs" and campaign.shown_arg("5") == "5"
