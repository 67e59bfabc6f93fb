"""Bus construction, the DBC frame codec the nodes share, and a fault-injecting bus for tests.

* :func:`make_bus` opens a python-can bus from the names python-can uses (``--interface``,
  ``--channel``, ``--bitrate``), turning every failure into one :class:`ConfigError` line.
* :class:`RigCodec` encodes and decodes the rig's frames through the project DBC
  (:mod:`can_bridge.dbc`), saturating physical values to the field's range instead of raising,
  and checks lengths with the DBC's accepted lengths (SYNC: 0 or 1 byte).
* :class:`FaultyBus` wraps a bus and injects transmit errors and bus-off the way a SocketCAN
  controller shows them: ``send`` raising, error frames on receive (``CAN_ERR_BUSOFF``,
  ``CAN_ERR_RESTARTED``) and a transmit queue that still holds the frames queued during bus-off
  when the controller restarts, unless the node flushes it.
"""

from __future__ import annotations

import collections
import ctypes
import logging
import struct
import sys
import threading
import time
from typing import Any, Iterable, Mapping

import can
from can.interfaces.virtual import VirtualBus

from analysis.errors import ConfigError
from can_bridge.dbc import accepted_lengths, load_dbc

log = logging.getLogger(__name__)

DEFAULT_INTERFACE = "socketcan"
DEFAULT_CHANNEL = "vcan0"
DEFAULT_BITRATE = 1_000_000
#: channel used when ``--channel`` is not given, per interface (python-can names)
DEFAULT_CHANNELS = {
    "socketcan": "vcan0",
    "virtual": "pals",
    # IPv4 group of python-can's udp_multicast; only ever used inside a network namespace in the
    # tests (route 224.0.0.0/4 via lo), never on a real network from this project's tests.
    "udp_multicast": "239.74.163.2",
}
#: interfaces whose bitrate is a property of the (virtual) link, not an open() argument
_NO_BITRATE = {"virtual", "udp_multicast", "socketcan"}

#: linux/can/error.h error classes carried in an error frame's arbitration id
CAN_ERR_BUSOFF = 0x00000040
CAN_ERR_RESTARTED = 0x00000100


def resolve_channel(interface: str, channel: str | None) -> str:
    if channel:
        return channel
    return DEFAULT_CHANNELS.get(interface, DEFAULT_CHANNEL)


def check_interface(interface: str) -> None:
    """ConfigError (one line, python-can's list) unless python-can has an interface of that name."""
    if interface not in can.VALID_INTERFACES:
        raise ConfigError(
            f"unknown CAN interface {interface!r}; python-can knows: "
            f"{', '.join(sorted(can.VALID_INTERFACES))}"
        )


def make_bus(
    interface: str = DEFAULT_INTERFACE,
    channel: str | None = None,
    bitrate: int | None = None,
    fast_receive: bool = True,
    own_ids: Iterable[int] = (),
    **kwargs: Any,
) -> can.BusABC:
    """Open a python-can bus; ConfigError (one line) if the interface/channel cannot be opened.

    ``fast_receive``: a ``udp_multicast`` bus comes wrapped in :class:`FastMulticastBus` (the
    same frames, a leaner receive path). ``own_ids``: the standard identifiers the node sends;
    a ``udp_multicast`` bus does not hand their loopback copies to it (:func:`drop_own_frames`),
    as SocketCAN does not.

    ``bitrate`` [bit/s] is passed to interfaces that set it at open time (e.g. ``pcan``,
    ``kvaser``); SocketCAN takes it from ``ip link`` and the virtual buses have none.
    """
    check_interface(interface)
    channel = resolve_channel(interface, channel)
    if bitrate is not None and interface not in _NO_BITRATE:
        kwargs["bitrate"] = int(bitrate)
    if interface == "virtual":
        kwargs.setdefault("receive_own_messages", False)
    try:
        if interface == "virtual":
            bus = OrderedVirtualBus(channel=channel, **kwargs)
        else:
            bus = can.Bus(interface=interface, channel=channel, **kwargs)
    except (can.CanError, OSError, ValueError, ImportError, TypeError) as exc:
        raise ConfigError(f"cannot open CAN bus {interface}/{channel}: {exc}") from None
    if interface == "udp_multicast":
        _enlarge_receive_buffer(bus)
        if own_ids:
            drop_own_frames(bus, own_ids)
        if fast_receive:
            fast = FastMulticastBus.wrap(bus)
            if fast is not None:
                return fast
    return bus


class OrderedVirtualBus(VirtualBus):
    """python-can's in-process ``virtual`` bus with one order of frames for every receiver, as on
    a CAN bus.

    VirtualBus.send copies a frame into the receivers' queues one after the other, unlocked: a
    node that answers the frame from its own queue can get its answer into a third node's queue
    first (the logger then saw a cycle's TPDO after the next SYNC, under load). Here a frame
    reaches every queue of the channel before another send on the channel starts. Receive
    queues are unbounded (``rx_queue_size=0``, python-can's default): a put never blocks while
    the lock is held.
    """

    _locks: dict[Any, threading.Lock] = {}
    _locks_guard = threading.Lock()

    def __init__(self, channel: Any = "channel-0", **kwargs: Any) -> None:
        if kwargs.get("rx_queue_size", 0):
            raise ValueError("OrderedVirtualBus needs unbounded receive queues (rx_queue_size=0)")
        super().__init__(channel=channel, **kwargs)
        with self._locks_guard:
            self._send_lock = self._locks.setdefault(self.channel_id, threading.Lock())

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        with self._send_lock:
            super().send(msg, timeout)

    def shutdown(self) -> None:
        super().shutdown()
        from can.interfaces.virtual import channels

        with self._locks_guard:  # the channel's last bus gone: so is its lock
            if self.channel_id not in channels:
                self._locks.pop(self.channel_id, None)


#: receive buffer asked for on datagram buses [bytes]: a --lockstep run bursts ~10 k frames/s
#: and each datagram costs ~1 kB of buffer, so the default ~200 kB overflows in 20 ms of a slow
#: reader (the logger): frames lost that a real CAN controller's FIFO plus the bus pace would keep.
#: 32 MiB (the kernel doubles it): the 10-min 1 kHz soak (12 k frames/s) lost 0.06 % of the
#: logger's frames after a 350-ms pause of the VM when only SO_RCVBUF was applied (capped by
#: net.core.rmem_max, 4 MiB here); the memory is only used while a reader is behind.
UDP_RCVBUF_BYTES = 32 * 1024 * 1024


def _enlarge_receive_buffer(bus) -> None:
    import socket

    sock = getattr(getattr(bus, "_multicast", None), "_socket", None)
    if sock is None:
        return
    # Python's socket module has no SO_RCVBUFFORCE: asm-generic/socket.h says 33 on Linux
    force = getattr(socket, "SO_RCVBUFFORCE", 33 if sys.platform.startswith("linux") else None)
    for opt in (force, socket.SO_RCVBUF):
        if opt is None:
            continue
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, UDP_RCVBUF_BYTES)
            return
        except OSError:  # SO_RCVBUFFORCE needs CAP_NET_ADMIN; SO_RCVBUF is capped by rmem_max
            continue


class FastMulticastBus:
    """python-can's ``udp_multicast`` bus with a lean receive path (send and the rest delegated).

    Every node on a datagram bus receives every frame of the bus, its own included; at 1 kHz with
    2x the rig's load plus background traffic that is ~12 000 frames/s per node. python-can's
    ``recv`` does a ``select`` even when data is waiting, then its generic filter and timeout
    loop and a dict update; this one reads with ``MSG_DONTWAIT`` first and only waits in
    ``select`` when nothing is queued, and builds the same checked ``Message`` from the same
    msgpack fields with the same kernel receive timestamp (SO_TIMESTAMPNS). Measured with queued
    frames: 11.6 us a frame against 13.3 us (the socket read and msgpack are most of both); the
    msgpack keys left as bytes take 1.7 us of msgpack's 3.2 us off that.
    """

    def __init__(self, inner, sock, ts_struct: str):
        import socket
        import struct

        self._inner = inner
        self._sock = sock
        self._select = __import__("select").select
        self._ts = struct.Struct(ts_struct)
        self._anc = socket.CMSG_SPACE(self._ts.size)
        self._flags = socket.MSG_DONTWAIT
        self._max = inner._multicast.max_buffer
        import msgpack

        self._unpack = msgpack.unpackb

    @classmethod
    def wrap(cls, bus) -> "FastMulticastBus | None":
        mc = getattr(bus, "_multicast", None)
        sock = getattr(mc, "_socket", None)
        if sock is None or not getattr(mc, "timestamp_nanosecond", False):
            return None  # not the python-can layout this was written against: keep python-can's
        try:
            return cls(bus, sock, mc.received_timestamp_struct)
        except (ImportError, AttributeError):
            return None

    def recv(self, timeout: float | None = None) -> can.Message | None:
        try:
            data, anc, _, _ = self._sock.recvmsg(self._max, self._anc, self._flags)
        except BlockingIOError:
            if timeout is not None and timeout <= 0:
                return None
            try:
                ready, _, _ = self._select([self._sock], [], [], timeout)
            except OSError as exc:
                raise can.CanOperationError(f"Failed to wait for IP/UDP socket: {exc}") from exc
            if not ready:
                return None
            try:
                data, anc, _, _ = self._sock.recvmsg(self._max, self._anc, self._flags)
            except BlockingIOError:
                return None
        except OSError as exc:
            raise can.CanOperationError(f"failed to receive via socket: {exc}") from exc
        try:
            # keys as bytes (half the unpacking time of decoding them); the one text value a
            # frame can carry, its channel, decoded as python-can's raw=False would
            d = self._unpack(data, raw=True)
            if anc:
                sec, ns = self._ts.unpack(anc[0][2][: self._ts.size])
                ts = sec + ns * 1e-9
            else:
                ts = d.get(b"timestamp", 0.0)
            channel = d.get(b"channel")
            if isinstance(channel, bytes):
                channel = channel.decode("utf-8")
            return can.Message(
                timestamp=ts,
                arbitration_id=d[b"arbitration_id"],
                is_extended_id=d[b"is_extended_id"],
                is_remote_frame=d[b"is_remote_frame"],
                is_error_frame=d[b"is_error_frame"],
                channel=channel,
                dlc=d[b"dlc"],
                data=d[b"data"],
                is_fd=d.get(b"is_fd", False),
                bitrate_switch=d.get(b"bitrate_switch", False),
                error_state_indicator=d.get(b"error_state_indicator", False),
                check=True,
            )
        except Exception as exc:  # noqa: BLE001 - a malformed datagram, as python-can reports it
            raise can.CanOperationError("could not unpack received message") from exc

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._inner.send(msg, timeout)

    def shutdown(self) -> None:
        self._inner.shutdown()

    def __getattr__(self, name):
        return getattr(self._inner, name)


def drop_own_frames(bus, standard_ids: Iterable[int]) -> bool:
    """Have the kernel drop the data frames with these standard identifiers a datagram bus
    receives; True if it will.

    A node passes the identifiers it sends itself: SocketCAN does not hand a node its own
    frames, python-can's ``udp_multicast`` loops every one back to every socket, and each costs
    the node a wake-up and a receive. A classic BPF socket filter (:func:`own_frame_filter`)
    reads the identifier from python-can's msgpack layout; a datagram of any other layout is
    received. Other buses are left as they are (False).
    """
    import socket

    inner = getattr(bus, "_inner", bus)
    sock = getattr(getattr(inner, "_multicast", None), "_socket", None)
    if sock is None or not sys.platform.startswith("linux"):
        return False
    prog = own_frame_filter(standard_ids)
    code = b"".join(struct.pack("HBBI", *ins) for ins in prog)
    buf = ctypes.create_string_buffer(code, len(code))
    fprog = struct.pack("HP", len(prog), ctypes.addressof(buf))  # struct sock_fprog
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_ATTACH_FILTER, fprog)  # the kernel copies it
    except OSError as exc:
        log.debug("bus: no socket filter (%s); own frames are received", exc)
        return False
    return True


#: linux/asm-generic/socket.h (Python's socket module does not name it)
SO_ATTACH_FILTER = 26
#: offset of the UDP payload in what a UDP socket's filter reads (its 8-byte header first)
_UDP_PAYLOAD = 8
# python-can's udp_multicast datagram: a msgpack map of 11 entries whose first key is
# "timestamp" (a float64), then "arbitration_id" (an unsigned int of 1, 2, 3 or 5 bytes),
# "is_extended_id" and "is_remote_frame" (bools). Offsets in the payload:
_MAP11, _KEY9, _F64, _KEY14 = 0x8B, 0xA9, 0xCB, 0xAE
_ID_AT = 35  # the id's first byte: a positive fixint, or 0xCC (uint8) / 0xCD (uint16) tag


def own_frame_filter(standard_ids: Iterable[int]) -> list[tuple[int, int, int, int]]:
    """Classic BPF program (code, jt, jf, k) that drops python-can udp_multicast datagrams of
    standard data frames with one of ``standard_ids`` and accepts every other datagram."""
    ids = sorted({int(i) for i in standard_ids})
    if any(not 0 <= i <= 0x7FF for i in ids):
        raise ValueError("standard CAN identifiers are 0..0x7FF")
    LDB, LDH, LDW, LDLEN = 0x30, 0x28, 0x20, 0x80  # BPF_LD | size | BPF_ABS, BPF_LD | BPF_LEN
    JEQ, JGT, JGE, RET, TAX, TXA = 0x15, 0x25, 0x35, 0x06, 0x07, 0x87
    P = _UDP_PAYLOAD
    # a datagram shorter than the last byte read (the uint16 id's is_remote_frame) is
    # received, as any this program cannot read (a load past the end would drop it)
    shortest = P + _ID_AT + 1 + 2 + 15 + 17 + 1
    # (code, k, jump-if-true label, jump-if-false label); labels resolved below
    asm: list = [
        (LDLEN, 0, None, None),
        (JGE, shortest, None, "accept"),
        (LDB, P, None, None),
        (JEQ, _MAP11, None, "accept"),
        (LDB, P + 1, None, None),
        (JEQ, _KEY9, None, "accept"),
        (LDB, P + 11, None, None),
        (JEQ, _F64, None, "accept"),
        (LDB, P + 20, None, None),
        (JEQ, _KEY14, None, "accept"),
        (LDW, P + 21, None, None),
        (JEQ, int.from_bytes(b"arbi", "big"), None, "accept"),
        (LDB, P + _ID_AT, None, None),
        (JGT, 0x7F, "tagged", None),
    ]

    # the id into X, then accept unless is_extended_id (after the id, 0xAE and the 14 bytes of
    # its key) and is_remote_frame (after that, 0xAF and 15 bytes) are false (0xC2); the id
    # back into A for the comparisons
    def id_then_check(load: int, value_at: int, width: int) -> list:
        extended_at = value_at + width + 15
        return [
            (load, P + value_at, None, None),
            (TAX, 0, None, None),
            (LDB, P + extended_at, None, None),
            (JEQ, 0xC2, None, "accept"),
            (LDB, P + extended_at + 17, None, None),
            (JEQ, 0xC2, None, "accept"),
            (TXA, 0, None, None),
            ("jump", "compare", None, None),
        ]

    asm += id_then_check(LDB, _ID_AT, 1)  # positive fixint: the tag is the id
    asm += [("tagged", None, None, None), (JEQ, 0xCC, None, "uint16")]
    asm += id_then_check(LDB, _ID_AT + 1, 1)
    asm += [("uint16", None, None, None), (JEQ, 0xCD, None, "accept")]
    asm += id_then_check(LDH, _ID_AT + 1, 2)  # BPF loads are big-endian, as msgpack is
    asm.append(("compare", None, None, None))
    for i in ids:
        asm.append((JEQ, i, "drop", None))
    asm += [("accept", None, None, None), (RET, 0xFFFFFFFF, None, None)]
    asm += [("drop", None, None, None), (RET, 0, None, None)]
    # resolve: labels are the entries with a str code; jumps are relative to the next instruction
    where: dict[str, int] = {}
    out: list = []
    for ins in asm:
        if isinstance(ins[0], str) and ins[0] != "jump":
            where[ins[0]] = len(out)
        else:
            out.append(ins)
    prog = []
    for n, (code, k, jt, jf) in enumerate(out):
        if code == "jump":
            prog.append((0x05, 0, 0, where[k] - n - 1))  # BPF_JMP | BPF_JA
            continue
        t = where[jt] - n - 1 if jt else 0
        f = where[jf] - n - 1 if jf else 0
        if not (0 <= t <= 255 and 0 <= f <= 255):
            raise ValueError("too many identifiers for one filter")
        prog.append((code, t, f, k))
    return prog


def socketcan_available(channel: str = "vcan0") -> tuple[bool, str]:
    """(usable, reason): whether this kernel has SocketCAN and ``channel`` exists."""
    import os
    import socket

    if not hasattr(socket, "AF_CAN"):
        return False, "Python was built without AF_CAN"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return False, f"kernel has no SocketCAN (socket(AF_CAN): {exc.strerror})"
    s.close()
    if not os.path.exists(f"/sys/class/net/{channel}"):
        return False, f"no CAN interface {channel} (ip link add dev {channel} type vcan)"
    return True, ""


class _StructLayout:
    """A message's payload as one ``struct`` format: its signals byte-aligned little-endian
    integers of 8, 16, 32 or 64 bits, encoded and decoded as cantools' ``Message.encode`` /
    ``decode`` do (rounding, scaling, saturation to the field) at a tenth of the cost."""

    _CODES = {8: "b", 16: "h", 32: "i", 64: "q"}

    def __init__(self, msg):
        from cantools.database.conversion import LinearConversion

        fmt, at = "<", 0
        # (name, lo, hi, scale, offset, raw lo, raw hi, to SI: None linear, True the raw value)
        self.signals = []
        for sig in sorted(msg.signals, key=lambda s: s.start):
            fmt += "x" * (sig.start // 8 - at)
            code = self._CODES[sig.length]
            fmt += code if sig.is_signed else code.upper()
            at = sig.start // 8 + sig.length // 8
            raw_lo, raw_hi = (
                (-(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1)
                if sig.is_signed
                else (0, (1 << sig.length) - 1)
            )
            conv = sig.conversion
            linear = type(conv) is LinearConversion
            # integer identity (a count, a state, a choice's number): the raw value itself
            raw_itself = not linear and all(
                type(conv.raw_to_scaled(r, False)) is int and conv.raw_to_scaled(r, False) == r
                for r in (0, 1, raw_lo, raw_hi)
            )
            self.signals.append(
                (
                    sig.name,
                    sig.minimum,
                    sig.maximum,
                    sig.scale,
                    sig.offset,
                    raw_lo,
                    raw_hi,
                    None
                    if linear
                    else True
                    if raw_itself
                    else (lambda raw, c=conv: c.raw_to_scaled(raw, False)),
                )
            )
        fmt += "x" * (msg.length - at)
        self.struct = struct.Struct(fmt)
        self.length = msg.length

    @classmethod
    def of(cls, msg) -> "_StructLayout | None":
        ends = []
        for s in msg.signals:
            if not (
                s.byte_order == "little_endian"
                and not s.is_float
                and s.start % 8 == 0
                and s.length in cls._CODES
                and s.multiplexer_ids is None
                and not s.is_multiplexer
            ):
                return None
            ends.append((s.start // 8, s.start // 8 + s.length // 8))
        ends.sort()
        if any(a[1] > b[0] for a, b in zip(ends, ends[1:])) or (ends and ends[-1][1] > msg.length):
            return None  # overlapping fields or a field past the length: cantools' business
        return cls(msg)

    def encode(self, values: Mapping[str, float]) -> bytes:
        raws = []
        for name, lo, hi, scale, offset, raw_lo, raw_hi, _ in self.signals:
            v = float(values.get(name, 0.0))
            if v != v:
                v = 0.0
            if lo is not None and v < lo:
                v = lo
            if hi is not None and v > hi:
                v = hi
            raw = round((v - offset) / scale)
            raws.append(raw_lo if raw < raw_lo else raw_hi if raw > raw_hi else raw)
        return self.struct.pack(*raws)

    def decode(self, payload: bytes) -> dict[str, float]:
        out = {}
        for (name, _, _, scale, offset, _, _, to_si), raw in zip(
            self.signals, self.struct.unpack_from(payload)
        ):
            if to_si is None:
                out[name] = raw * scale + offset
            elif to_si is True:
                out[name] = raw
            else:
                out[name] = to_si(raw)
        return out


class RigCodec:
    """Encode/decode rig frames by COB-ID through the DBC (one cantools Message per identifier).

    Messages whose signals are all byte-aligned little-endian integers (every one of the rig's
    but the EMCY, whose vendor field is 40 bits) go through a ``struct`` layout made from the
    DBC, the same bytes and values as cantools gives (``fast=False``: cantools for every one).
    """

    def __init__(self, db=None, fast: bool = True):
        self.db = db if db is not None else load_dbc()
        self._by_id = {m.frame_id: m for m in self.db.messages}
        self._lengths = {fid: accepted_lengths(m) for fid, m in self._by_id.items()}
        self._fast: dict[int, _StructLayout] = {}
        if fast:
            for fid, m in self._by_id.items():
                layout = _StructLayout.of(m)
                if layout is not None:
                    self._fast[fid] = layout

    def knows(self, frame_id: int) -> bool:
        return frame_id in self._by_id

    def lengths(self, frame_id: int) -> tuple[int, ...]:
        return self._lengths[frame_id]

    @property
    def lengths_by_id(self) -> Mapping[int, tuple[int, ...]]:
        """The accepted payload lengths of every identifier the DBC knows (one lookup a frame)."""
        return self._lengths

    def length_ok(self, frame_id: int, length: int) -> bool:
        return length in self._lengths.get(frame_id, ())

    def message(self, frame_id: int):
        return self._by_id[frame_id]

    def encode(self, frame_id: int, values: Mapping[str, float]) -> bytes:
        """Payload for ``values`` (SI units), each saturated to its signal's DBC range.

        Saturation is what the real node does: a sensor value beyond its field's range is sent
        as the field's extreme, never wrapped.
        """
        fast = self._fast.get(frame_id)
        if fast is not None:
            return fast.encode(values)
        msg = self._by_id[frame_id]
        data = {}
        for sig in msg.signals:
            v = float(values.get(sig.name, 0.0))
            if v != v:  # NaN: no meaningful field value; send 0 (decoders see a flat sample)
                v = 0.0
            lo, hi = sig.minimum, sig.maximum
            if lo is not None and v < lo:
                v = lo
            if hi is not None and v > hi:
                v = hi
            data[sig.name] = v
        return bytes(msg.encode(data, scaling=True, strict=False))

    def frame(self, frame_id: int, values: Mapping[str, float]) -> can.Message:
        return can.Message(
            arbitration_id=frame_id, data=self.encode(frame_id, values), is_extended_id=False
        )

    def decode(self, frame_id: int, data: bytes) -> dict[str, float]:
        """SI values of a frame whose length :meth:`length_ok` accepted (signals past a shorter
        frame's data are 0; bytes past the DBC's length, as a SYNC's counter, are not decoded)."""
        fast = self._fast.get(frame_id)
        payload = bytes(data)
        if fast is not None:
            if len(payload) < fast.length:
                payload = payload + bytes(fast.length - len(payload))
            return fast.decode(payload)
        msg = self._by_id[frame_id]
        if len(payload) < msg.length:
            payload = payload + bytes(msg.length - len(payload))
        return msg.decode(payload, decode_choices=False, scaling=True)


class FaultyBus:
    """A bus wrapper that injects transmit errors and bus-off (for the fault tests).

    * :meth:`inject_errors` ``(n)``: the next ``n`` sends raise ``can.CanOperationError``, as a
      SocketCAN write does on a transient error (the frame is not sent).
    * :meth:`bus_off`: the controller leaves the bus. One error frame with ``CAN_ERR_BUSOFF`` is
      received; frames sent meanwhile go to a bounded transmit queue (a kernel qdisc) and raise
      ``CanOperationError`` once it is full; frames other nodes send are lost.
    * :meth:`recover`: the controller restarts: a ``CAN_ERR_RESTARTED`` error frame is received
      and whatever is still queued is transmitted - stale frames, unless the node called
      :meth:`flush_tx_buffer` in between. ``stale_sent`` counts those.
    """

    def __init__(self, inner: can.BusABC, tx_queue_len: int = 10):
        self.inner = inner
        self.tx_queue_len = int(tx_queue_len)
        self._lock = threading.Lock()
        self._errors_left = 0
        self._off = False
        self._queue: collections.deque[can.Message] = collections.deque()
        self._rx_events: collections.deque[can.Message] = collections.deque()
        self.sent = 0
        self.send_errors = 0
        self.stale_sent = 0
        self.flushed = 0
        self.lost_rx = 0
        self.channel_info = f"faulty({getattr(inner, 'channel_info', '?')})"

    # -- fault control ---------------------------------------------------------------------
    def inject_errors(self, n: int) -> None:
        with self._lock:
            self._errors_left += int(n)

    def bus_off(self) -> None:
        with self._lock:
            self._off = True
            self._rx_events.append(
                can.Message(
                    arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, timestamp=time.time()
                )
            )

    def recover(self) -> None:
        with self._lock:
            self._off = False
            stale = list(self._queue)
            self._queue.clear()
            self._rx_events.append(
                can.Message(
                    arbitration_id=CAN_ERR_RESTARTED, is_error_frame=True, timestamp=time.time()
                )
            )
        for msg in stale:
            self.inner.send(msg)
            self.stale_sent += 1
            self.sent += 1

    @property
    def is_off(self) -> bool:
        return self._off

    # -- BusABC surface the nodes use ------------------------------------------------------
    @property
    def state(self) -> can.BusState:
        return can.BusState.ERROR if self._off else can.BusState.ACTIVE

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        with self._lock:
            if self._errors_left > 0:
                self._errors_left -= 1
                self.send_errors += 1
                raise can.CanOperationError("injected transmit error")
            if self._off:
                if len(self._queue) >= self.tx_queue_len:
                    self.send_errors += 1
                    raise can.CanOperationError("No buffer space available (bus-off)")
                self._queue.append(msg)
                return
        self.inner.send(msg, timeout=timeout)
        self.sent += 1

    def recv(self, timeout: float | None = None) -> can.Message | None:
        with self._lock:
            if self._rx_events:
                return self._rx_events.popleft()
            off = self._off
        if off:
            msg = self.inner.recv(timeout=timeout)
            if msg is not None:
                self.lost_rx += 1  # a bus-off controller receives nothing
            return None
        return self.inner.recv(timeout=timeout)

    def flush_tx_buffer(self) -> None:
        with self._lock:
            self.flushed += len(self._queue)
            self._queue.clear()

    def shutdown(self) -> None:
        self.inner.shutdown()
