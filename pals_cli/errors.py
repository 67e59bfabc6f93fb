"""Turn domain errors into one clear line and a non-zero exit (never a traceback); print a
reader's problems once."""

from __future__ import annotations

import contextlib
import functools
import logging
import os
import sys

import click

from analysis.errors import PalsError


def clean_errors(fn):
    """Decorator for click commands: known errors -> ``error: <message>`` on stderr, exit 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            result = fn(*args, **kwargs)
            sys.stdout.flush()  # a closed pipe shows here, not in the interpreter's exit
            return result
        except BrokenPipeError:
            raise SystemExit(_stdout_closed())
        except click.exceptions.Exit:
            raise
        except click.ClickException:
            raise
        except PalsError as exc:
            raise SystemExit(_fail(str(exc), exc.exit_code))
        except FileNotFoundError as exc:
            raise SystemExit(_fail(f"no such file: {exc.filename or exc}", 2))
        except IsADirectoryError as exc:
            raise SystemExit(_fail(f"is a directory: {exc.filename or exc}", 2))
        except PermissionError as exc:
            raise SystemExit(_fail(f"permission denied: {exc.filename or exc}", 2))
        except OSError as exc:
            raise SystemExit(_fail(f"{exc.strerror or exc}: {exc.filename or ''}".rstrip(": "), 2))
        except KeyboardInterrupt:
            raise SystemExit(_fail("interrupted", 130))

    return wrapper


def _stdout_closed() -> int:
    """The reader of stdout has gone (``pals ... | head``): stop quietly, as a tool killed by
    SIGPIPE does (exit 128 + 13), with stdout pointed at /dev/null so the exit flush is silent."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    return 141


def _fail(message: str, code: int) -> int:
    click.echo(f"error: {message}", err=True)
    return code


@contextlib.contextmanager
def problems_printed_once(logger: str = "can_bridge"):
    """While a command reads logs whose problems come back in its result (and are printed once),
    ``logger`` logs errors only, unless ``pals -v`` asked for more. Its level is restored after:
    in-process callers (tests, CliRunner) keep their logging."""
    reader_log = logging.getLogger(logger)
    saved = reader_log.level
    if logging.getLogger().getEffectiveLevel() >= logging.WARNING:
        reader_log.setLevel(logging.ERROR)
    try:
        yield
    finally:
        reader_log.setLevel(saved)
