"""A command run in-process (CliRunner, as the tests do) leaves the logging as it found it.

`pals report`, `pals convert` and `pals residual` print a log's problems once and keep the
readers' loggers quiet meanwhile; a level left behind would hide later warnings from every
caller in the process (a test's caplog among them).
"""

from __future__ import annotations

import logging

import pytest
from click.testing import CliRunner
from repo_files import FILES

from pals_cli.main import cli

BAD_LOG = FILES / "rig_small_bad.log"  # frames of wrong length and unknown identifiers
# too short for a replay: `pals residual` stops after reading it
SHORT_LOG = FILES / "rig_small.log"


def _state() -> dict:
    loggers = {"": logging.getLogger()}
    loggers.update(
        (n, lg)
        for n, lg in logging.root.manager.loggerDict.items()
        if isinstance(lg, logging.Logger)
    )
    return {
        "disable": logging.root.manager.disable,
        **{
            n: (lg.level, lg.propagate, lg.disabled, tuple(lg.handlers))
            for n, lg in loggers.items()
        },
    }


@pytest.mark.parametrize(
    "args",
    [
        lambda tmp: ["report", BAD_LOG],
        lambda tmp: ["convert", BAD_LOG, tmp / "out.mcap"],
        lambda tmp: ["convert", BAD_LOG, tmp / "out.blf"],
        lambda tmp: ["residual", SHORT_LOG],
    ],
    ids=["report", "convert-mcap", "convert-blf", "residual"],
)
def test_command_leaves_logging_as_it_was(tmp_path, args, caplog):
    for name in ("can_bridge", "can_bridge.logfiles", "analysis", "drake_systems"):
        logging.getLogger(name)  # exist before the run: their state is compared
    before = _state()
    args = [str(a) for a in args(tmp_path)]
    result = CliRunner().invoke(cli, args)
    assert result.exception is None or isinstance(result.exception, SystemExit), result.output
    if args[0] != "residual":  # the log's problems were printed, once each
        assert result.exit_code == 0, result.output
        warned = [line for line in result.output.splitlines() if line.startswith("warning: ")]
        assert warned and len(warned) == len(set(warned)), result.output
    after = _state()
    assert {k: v for k, v in after.items() if k in before} == before
    # a bridge warning after the run reaches the caller
    with caplog.at_level("WARNING"):
        logging.getLogger("can_bridge.run").warning("compiled plant engine unavailable (test)")
    assert "compiled plant engine unavailable (test)" in caplog.text
