"""Transitional: the tables of logs are :mod:`analysis.log_tables`, and loading a log file is
``can_bridge.logfiles.load_log`` (the readers' layer). Re-exported here for the importers
that have not moved yet.
"""

from analysis.log_tables import (  # noqa: F401
    POWER_PARAMETERS,
    REPORT_SIGNALS,
    RIG_SIGNALS,
    LoadedLog,
    add_derived_signals,
    can_messages_to_topics,
    describe,
    topic_ends,
)


def load_log(path, *, overrides=None, signals=None):
    """``can_bridge.logfiles.load_log`` (transitional)."""
    from can_bridge.logfiles.load import load_log as load

    return load(path, overrides=overrides, signals=signals)


def detect_format(path):
    """``can_bridge.logfiles.detect_format`` (transitional)."""
    from can_bridge.logfiles.load import detect_format as detect

    return detect(path)
