"""A closed stdout (`pals ... | head -1`) ends a command quietly, as SIGPIPE ends a C tool."""

import subprocess
import sys

import pytest
from repo_files import REPO, SAMPLE_LOG


@pytest.mark.parametrize("args", [["residual", "--list"], ["report", str(SAMPLE_LOG)]])
def test_a_closed_pipe_is_neither_an_error_line_nor_a_traceback(args):
    proc = subprocess.Popen(
        [sys.executable, "-m", "pals_cli.main", *args],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    proc.stdout.close()  # the reader is gone before the command writes a line
    err = proc.stderr.read().decode()
    code = proc.wait(timeout=120)
    assert (
        "error" not in err.lower() and "Traceback" not in err and "Exception ignored" not in err
    ), err
    # 141 is ours (128 + SIGPIPE); rich's console, which prints the report's table, ends a
    # closed pipe with its own exit 1, quietly as well
    assert code in (0, 1, 141), (code, err)
