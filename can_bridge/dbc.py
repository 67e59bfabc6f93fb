"""The project's DBC (``pals_rig.dbc``) and EDS (``pals_drive.eds``): loading and small queries.

The DBC is the single source of truth for the CAN layout of ``tests/files/can-schema.md``:
identifiers, lengths, bit positions, signedness and the scale factors to SI units. Everything
that encodes or decodes rig frames (the vectorized decoder, the bridge nodes, ``pals convert``)
takes the layout from here; ``tests/test_dbc_spec.py`` holds it against every row of the spec.
"""

from __future__ import annotations

import functools
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from analysis.errors import ConfigError

if TYPE_CHECKING:  # cantools (with python-can, ~1 s to import) only where a database is loaded
    from cantools.database.can import Database, Message

DBC_PATH = Path(__file__).with_name("pals_rig.dbc")
#: The DBC's decode layout, generated from cantools' parse of it (:func:`write_layout`), so
#: reading a log (``pals report``) needs no cantools import; ``tests/test_report_speed.py``
#: checks it is what cantools reads from the DBC now.
LAYOUT_PATH = Path(__file__).with_name("pals_rig_layout.json")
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
    import cantools

    try:
        return cantools.database.load_file(path, database_format="dbc", strict=True)
    except FileNotFoundError:
        raise ConfigError(f"DBC file not found: {path}") from None
    except (
        cantools.database.errors.ParseError,
        cantools.database.UnsupportedDatabaseFormatError,
        ValueError,
        UnicodeDecodeError,
    ) as exc:
        raise ConfigError(f"cannot read DBC {path}: {str(exc).splitlines()[0]}") from None


def load_dbc(path: str | Path | None = None) -> Database:
    """The cantools database of ``path`` (default: the project's ``pals_rig.dbc``), cached."""
    return _load(str(Path(path) if path is not None else DBC_PATH))


def accepted_lengths(message: Message) -> tuple[int, ...]:
    """Data lengths [bytes] a frame of ``message`` may have to be decoded.

    The nominal length, down to the message's ``MinDLC`` and up to its ``MaxDLC`` attribute
    where the DBC sets them (SYNC: declared with 0 bytes, 1 with the CiA 301 counter). Signals
    beyond a shorter frame's data decode as 0; bytes beyond the nominal length are not decoded.
    """
    if isinstance(message, LayoutMessage):
        return message.lengths
    attributes = message.dbc.attributes if message.dbc is not None else {}
    minimum = maximum = message.length
    if "MinDLC" in attributes:
        minimum = min(int(attributes["MinDLC"].value), message.length)
    if "MaxDLC" in attributes:
        maximum = max(int(attributes["MaxDLC"].value), message.length)
    return tuple(range(minimum, maximum + 1))


# --------------------------------------------------------------------------- decode layout


@dataclass(frozen=True)
class LayoutSignal:
    """What the vectorized decoder reads of a cantools ``Signal`` (same attribute names)."""

    name: str
    start: int
    length: int
    byte_order: str
    is_signed: bool
    is_float: bool
    scale: float | int
    offset: float | int


@dataclass(frozen=True)
class LayoutMessage:
    """What the decoder reads of a cantools ``Message``; ``lengths``: :func:`accepted_lengths`."""

    name: str
    frame_id: int
    is_extended_frame: bool
    length: int
    signals: tuple[LayoutSignal, ...]
    lengths: tuple[int, ...]
    multiplexed: bool = False

    def is_multiplexed(self) -> bool:
        return self.multiplexed


@dataclass(frozen=True)
class Layout:
    """A DBC's messages as the decoder needs them (``messages`` in DBC order, like cantools)."""

    messages: tuple[LayoutMessage, ...]


_SIGNAL_FIELDS = (
    "name",
    "start",
    "length",
    "byte_order",
    "is_signed",
    "is_float",
    "scale",
    "offset",
)


def layout_json(db: Database, dbc_bytes: bytes) -> str:
    """The decode layout of ``db`` as JSON text (keyed by the SHA-256 of the DBC's bytes)."""
    messages = [
        {
            "name": m.name,
            "frame_id": m.frame_id,
            "is_extended_frame": m.is_extended_frame,
            "length": m.length,
            "lengths": list(accepted_lengths(m)),
            "multiplexed": bool(m.is_multiplexed()),
            "signals": [{k: getattr(sg, k) for k in _SIGNAL_FIELDS} for sg in m.signals],
        }
        for m in db.messages
    ]
    # ints stay ints (cantools keeps integer arithmetic for integer scale/offset), floats
    # round-trip exactly through repr
    return (
        json.dumps(
            {"dbc_sha256": hashlib.sha256(dbc_bytes).hexdigest(), "messages": messages}, indent=1
        )
        + "\n"
    )


def write_layout() -> None:
    """Regenerate :data:`LAYOUT_PATH` from the DBC (after editing ``pals_rig.dbc``)."""
    LAYOUT_PATH.write_text(layout_json(load_dbc(), DBC_PATH.read_bytes()), encoding="utf-8")


def _layout_from(data: dict) -> Layout:
    return Layout(
        tuple(
            LayoutMessage(
                m["name"],
                m["frame_id"],
                m["is_extended_frame"],
                m["length"],
                tuple(LayoutSignal(**sg) for sg in m["signals"]),
                tuple(m["lengths"]),
                m["multiplexed"],
            )
            for m in data["messages"]
        )
    )


@functools.lru_cache(maxsize=1)
def _project_layout() -> Layout:
    try:
        data = json.loads(LAYOUT_PATH.read_text(encoding="utf-8"))
        fresh = data.get("dbc_sha256") == hashlib.sha256(DBC_PATH.read_bytes()).hexdigest()
    except (OSError, ValueError):
        fresh = False
    if not fresh:  # the DBC was edited after the layout was written: read the DBC itself
        data = json.loads(layout_json(load_dbc(), DBC_PATH.read_bytes()))
    return _layout_from(data)


def load_layout(path: str | Path | None = None) -> Layout:
    """The decode layout of the DBC at ``path`` (default: the project's, from
    :data:`LAYOUT_PATH` without importing cantools while it matches the DBC)."""
    if path is None or Path(path).resolve() == DBC_PATH.resolve():
        return _project_layout()
    p = Path(path)
    return _layout_from(json.loads(layout_json(load_dbc(p), p.read_bytes())))


if __name__ == "__main__":
    write_layout()
