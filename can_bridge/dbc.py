"""The project's DBC (``pals_rig.dbc``) and EDS (``pals_drive.eds``): loading and small queries.

The DBC is the single source of truth for the CAN layout of ``shared/spec/can-schema.md``:
identifiers, lengths, bit positions, signedness and the scale factors to SI units. Everything
that encodes or decodes rig frames (the vectorized decoder, the bridge nodes, ``pals convert``)
takes the layout from here; ``tests/test_dbc_spec.py`` holds it against every row of the spec.
"""

from __future__ import annotations

import functools
from pathlib import Path

import cantools
from cantools.database.can import Database, Message

from analysis.errors import ConfigError

DBC_PATH = Path(__file__).with_name("pals_rig.dbc")
EDS_PATH = Path(__file__).with_name("pals_drive.eds")

#: Node-IDs of the schema (CiA 301 node-IDs: COB-IDs are function code + node-ID).
DRIVE_NODE_ID = 1
RIG_IO_NODE_ID = 2

#: Motor encoder increments per motor-shaft revolution and gearbox ratio HSS:LSS (spec).
ENCODER_INCREMENTS_PER_REV = 131072
GEAR_RATIO = 40
#: Rated current 0x6075 [A] and rated torque 0x6076 [N*m] at the motor shaft (spec).
RATED_CURRENT_A = 5.62
RATED_TORQUE_NM = 2.866


@functools.lru_cache(maxsize=8)
def _load(path: str) -> Database:
    try:
        return cantools.database.load_file(path, database_format="dbc", strict=True)
    except FileNotFoundError:
        raise ConfigError(f"DBC file not found: {path}") from None
    except (cantools.database.errors.ParseError, cantools.database.UnsupportedDatabaseFormatError,
            ValueError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read DBC {path}: {str(exc).splitlines()[0]}") from None


def load_dbc(path: str | Path | None = None) -> Database:
    """The cantools database of ``path`` (default: the project's ``pals_rig.dbc``), cached."""
    return _load(str(Path(path) if path is not None else DBC_PATH))


def accepted_lengths(message: Message) -> tuple[int, ...]:
    """Data lengths [bytes] a frame of ``message`` may have to be decoded.

    The nominal length, and down to the message's ``MinDLC`` attribute where the DBC sets one
    (SYNC: 0 or 1 byte, CiA 301). Signals beyond a shorter frame's data decode as 0.
    """
    attributes = message.dbc.attributes if message.dbc is not None else {}
    minimum = message.length
    if "MinDLC" in attributes:
        minimum = min(int(attributes["MinDLC"].value), message.length)
    return tuple(range(minimum, message.length + 1))
