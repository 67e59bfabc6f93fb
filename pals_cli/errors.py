"""Turn domain errors into one clear line and a non-zero exit (never a traceback)."""

from __future__ import annotations

import functools

import click

from analysis.errors import PalsError


def clean_errors(fn):
    """Decorator for click commands: known errors -> ``error: <message>`` on stderr, exit 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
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


def _fail(message: str, code: int) -> int:
    click.echo(f"error: {message}", err=True)
    return code
