"""Domain errors shared by every pals package (standard library only).

The CLI turns a :class:`PalsError` into one clear line and a non-zero exit; library code raises
them with a message a rig engineer can act on (which file, which frame, which option).
"""


class PalsError(Exception):
    """A problem with the user's input or environment, reported as one line."""

    exit_code = 2


class LogFormatError(PalsError):
    """A log that cannot be read (unknown format, corrupt, truncated beyond use, no rig frames)."""


class ConfigError(PalsError):
    """A bad option value, parameter name or model file."""
