"""Paths of the fixtures the tests read: every one is inside the repository, under tests/files/.

- ``SAMPLE_LOG``: 5 s of a 2 Hz harmonic road on the rig bus, candump ``-L`` text (5100 frames);
  ``SAMPLE_README`` describes it and gives the figures an independent decoder computed from it.
- ``CAN_SCHEMA``: the rig CAN schema (identifiers, layouts, scalings) the DBC and EDS must encode.
"""

from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
FILES = REPO / "tests" / "files"
SAMPLE_LOG = FILES / "rig-2hz-sample.log"
SAMPLE_README = FILES / "rig-2hz-sample.md"
CAN_SCHEMA = FILES / "can-schema.md"
