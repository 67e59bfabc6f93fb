"""An MCAP file's channels as DataFrames, for the tests: ``can_bridge.logfiles.read_mcap`` (numpy
columns) made tables by ``analysis.log_tables.mcap_tables``, as ``pals report`` makes them."""

from __future__ import annotations

from analysis.log_tables import McapTables, mcap_tables
from can_bridge.logfiles.mcap_reader import read_mcap


def read_mcap_tables(path, **kwargs) -> McapTables:
    """``read_mcap(path, **kwargs)`` with DataFrames for topics and raw frames."""
    return mcap_tables(read_mcap(path, **kwargs))
