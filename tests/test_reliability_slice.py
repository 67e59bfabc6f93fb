"""A CI-sized slice of the reliability campaign (the whole one: ``python bench/campaign.py``).

* the mutation fuzzer of ``bench/fuzz/run.py`` on every reader, in worker processes under its
  time and memory limits: 40 mutants per format plus an empty file, a directory and a FIFO,
  with no crash and no hang;
* one SIGKILL of ``pals bridge log`` at a random frame: every file readable, < 1 s lost;
* disk full (a 256 kB tmpfs, needs root): one clear error line, exit 2, files readable.
"""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench" / "fuzz"))
sys.path.insert(0, str(REPO / "bench"))

import campaign  # noqa: E402
import run as fuzz_run  # noqa: E402

FORMATS = ("mcap", "log", "asc", "blf", "trc", "dbc")


@pytest.mark.parametrize("fmt", FORMATS)
def test_fuzz_slice_no_crash_no_hang(fmt):
    r = fuzz_run.fuzz_format(fmt, 40, base_seed=2026, timeout_s=20.0, memory_mb=1024)
    assert r["inputs"] == (40 if fmt == "dbc" else 43)
    assert r["counts"]["crash"] == 0 and r["counts"]["hang"] == 0, r["examples"]
    if fmt != "dbc":  # empty file, directory and FIFO are refused, not read
        for special in ("empty", "directory", "fifo"):
            assert r["by_mutation"][special] == {"rejected": 1}, (special, r["by_mutation"])


class _Args:
    kill_runs = 1
    seed = 5


@pytest.fixture
def rows():
    campaign.ROWS.clear()
    yield campaign.ROWS
    campaign.ROWS.clear()


def test_one_sigkill_of_the_logger_leaves_every_file_readable(rows, capsys):
    campaign.part_kill9(_Args())
    assert [r["test"] for r in rows] == [
        "kill -9 logger, .mcap",
        "kill -9 logger, .blf",
        "kill -9 logger, .log",
    ]
    for r in rows:
        assert r["ok"], r


def _can_mount_tmpfs() -> bool:
    return os.geteuid() == 0 and shutil.which("mount") is not None


@pytest.mark.skipif(not _can_mount_tmpfs(), reason="mounting a tmpfs needs root")
def test_disk_full_is_one_clear_error_and_what_was_written_stays_readable(rows):
    campaign.part_diskfull(_Args())
    (r,) = rows
    if r["ok"] is None:
        pytest.skip(r["measured"])
    assert r["ok"], r
    assert "No space left on device" in r["measured"]
