"""The gateway logger: every frame of the rig bus to candump/ASC/BLF/TRC files and/or MCAP.

No Drake on this path (``pals bridge log`` runs on boards without pydrake): python-can,
cantools (through :mod:`can_bridge.bus`) and the pandas-free MCAP writer only. The MCAP file
(written in place, ``atomic=False``, small chunks: a SIGKILL loses at most the open chunk) has
``/can/raw`` (every frame as received), one row per SYNC cycle on each schema topic the bus
carries (the TPDOs after SYNC k and the RPDO1 received during period k; a missing frame's
signals NaN, the mode of operation held) and ``/can/network`` (NMT, heartbeat, EMCY). Counters:
frames per identifier, rejects by reason, bus load per 1-s window (a lower bound: no stuffing).
Time base ``wall``: receive timestamps (MCAP: seconds from the first frame); ``sync``: SYNC k at
k * period, the other frames of a cycle back to back after it at the bit rate (the same log
from every run of a lockstep case). docs/mcap.md gives the rules in full.
"""

from __future__ import annotations

import json
import logging
import math
import operator
import os
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from analysis import schema
from analysis.errors import ConfigError
from can_bridge.bus import DEFAULT_BITRATE, RigCodec
from can_bridge.drive_node import RIG_TPDO1, RPDO1, RPDO2, TPDO1, TPDO2
from can_bridge.logfiles.candump_writer import CandumpWriter
from can_bridge.nmt import HEARTBEAT_BASE, NMT_COB_ID, SYNC_COB_ID

log = logging.getLogger(__name__)

#: frame file formats, by suffix (candump -L text: can_bridge.logfiles; the others: python-can's)
FILE_SUFFIXES = (".log", ".asc", ".blf", ".trc")
MCAP_SUFFIX = ".mcap"
#: uncompressed BLF container / MCAP chunk [bytes]: at the rig's ~60 kB/s (BLF) and ~300 kB/s
#: (MCAP JSON) these close every ~0.2-0.3 s, so a SIGKILL loses well under 1 s.
BLF_CONTAINER_BYTES = 16 * 1024
MCAP_CHUNK_BYTES = 64 * 1024
FLUSH_INTERVAL_S = 0.25
#: at most this long [s] the logger goes on with the frames already received once told to stop
DRAIN_S = 2.0
#: raw frames buffered before one block write to MCAP (the per-message path costs ~4x more)
BATCH_FRAMES = 512
#: frames between two progress writes of a logger that is behind (~400 lockstep cycles)
PROGRESS_FRAMES = 2048

#: per-cycle PDOs and the event-driven frames that go to /can/network
CYCLE_IDS = (TPDO1, TPDO2, RIG_TPDO1, RPDO1)
NETWORK_TOPIC = schema.NETWORK.name


def frame_bits(dlc: int, extended: bool = False) -> int:
    """Bits a classic data frame occupies on the bus, stuffing excluded (incl. 3-bit IFS)."""
    return (67 if extended else 47) + 8 * dlc


@dataclass
class LoggerStats:
    frames: int = 0
    per_id: Counter = field(default_factory=Counter)
    rejects: Counter = field(default_factory=Counter)
    cycles: int = 0
    first_s: float | None = None
    last_s: float | None = None
    load_windows: list[float] = field(default_factory=list)  # bus load per completed 1-s window
    trc_left_out: int = 0  # remote and error frames a .trc output cannot store
    _window_start: float | None = None
    _window_bits: int = 0


class GatewayLogger:
    """Write every frame to ``outputs`` (suffix picks the format); :meth:`close` -> summary dict."""

    def __init__(
        self,
        outputs: list[str | os.PathLike],
        *,
        codec: RigCodec | None = None,
        bitrate: int = DEFAULT_BITRATE,
        time_base: str = "wall",
        period_s: float | None = None,
        channel: str = "can0",
        metadata: dict[str, Any] | None = None,
        flush_interval_s: float = FLUSH_INTERVAL_S,
        mcap_chunk_bytes: int = MCAP_CHUNK_BYTES,
        blf_container_bytes: int = BLF_CONTAINER_BYTES,
        mcap_encoding: str = "protobuf",
    ):
        if not outputs:
            raise ConfigError("give at least one --out file (.log, .asc, .blf, .trc or .mcap)")
        if time_base not in ("wall", "sync"):
            raise ConfigError(f"time base must be wall or sync, got {time_base!r}")
        if time_base == "sync" and not (period_s and period_s > 0):
            raise ConfigError("time base 'sync' needs the SYNC period (--rate)")
        self.codec = codec or RigCodec()
        self._lengths = self.codec.lengths_by_id  # an unknown identifier has none
        self.bitrate = int(bitrate)
        self.time_base = time_base
        self.period_s = period_s
        self.channel = channel
        self.flush_interval_s = flush_interval_s
        #: flush every ``flush_interval_s`` from on_message (off where a RoadStartLogger does it)
        self.auto_flush = True
        self.mcap_encoding = mcap_encoding  # message encoding of .mcap outputs: protobuf | json
        self.stats = LoggerStats()
        self.paths = [Path(p) for p in outputs]
        for p in self.paths:
            s = p.suffix.lower()
            if s not in FILE_SUFFIXES + (MCAP_SUFFIX,):
                raise ConfigError(
                    f"{p}: unknown log format {s or '(no suffix)'!r}; "
                    f"use .log, .asc, .blf, .trc or .mcap"
                )
            if p.is_dir():
                raise ConfigError(f"{p}: is a directory")
            if not p.parent.exists():
                raise ConfigError(f"{p}: directory {p.parent} does not exist")
        self._writers: list[tuple[str, Any]] = []
        self.mcap = None
        try:
            for p in self.paths:
                s = p.suffix.lower()
                if s == MCAP_SUFFIX:
                    self._open_mcap(p, mcap_chunk_bytes, metadata or {})
                elif s == ".blf":
                    self._writers.append(
                        (
                            s,
                            can.BLFWriter(
                                str(p), channel=1, max_container_size=blf_container_bytes
                            ),
                        )
                    )
                elif s == ".asc":
                    self._writers.append((s, can.ASCWriter(str(p), channel=1)))
                elif s == ".trc":
                    self._writers.append((s, can.TRCWriter(str(p), channel=1)))
                else:
                    self._writers.append((s, CandumpWriter(p, channel=channel)))
        except BaseException:
            self._close_writers()
            raise
        #: writers that store wall-dated times (all but candump's .log)
        self._dated_writers = any(suffix != ".log" for suffix, _ in self._writers)
        self._last_flush = time.monotonic()
        self._t0_wall: float | None = None
        self._sync_index = -1
        self._sync_wall: float | None = None
        self._cycle_bits = 0  # bits on the bus since the current SYNC (sync time base)
        self._first_sync_s = 0.0
        self._last_t = -1.0
        self._dated_shift_s: float | None = None
        self._cycle: dict[int, dict[str, float]] = {}
        self._cycle_time: float | None = None
        self._mode = math.nan
        self._net_last = {s: math.nan for s in schema.NETWORK.signal_names}
        self._closed = False
        self.summary: dict | None = None
        # MCAP batches (time, id, payload, extended, remote, dlc), written at least
        self._raw: list[tuple[float, int, bytes, bool, bool, int]] = []
        self._rows: dict[str, list] = {}  # every flush interval

    # -- setup -----------------------------------------------------------------------------
    def _open_mcap(self, path: Path, chunk: int, metadata: dict[str, Any]) -> None:
        from can_bridge.logfiles.mcap_writer import McapLogWriter

        # the logger flushes on its own interval (flush()), cycle-aware: none of the writer's
        self.mcap = McapLogWriter(
            path,
            atomic=False,
            chunk_size=chunk,
            flush_interval_s=float("inf"),
            encoding=self.mcap_encoding,
        )
        on_bus = {s.name for m in self.codec.db.messages for s in m.signals}
        self._topics: dict[str, tuple[str, ...]] = {}
        for topic in schema.TOPICS:
            sigs = tuple(s for s in topic.signal_names if s in on_bus)
            if not sigs:
                continue
            if topic.name == NETWORK_TOPIC:
                sigs = topic.signal_names
            self.mcap.add_topic(topic, sigs)
            self._topics[topic.name] = sigs
        # a cycle's rows: its frames' decoded values picked per topic (in the topic's order)
        self._frame_nan = {
            fid: {sig.name: math.nan for sig in self.codec.message(fid).signals}
            for fid in CYCLE_IDS
        }
        self._row_nan = {
            s: math.nan
            for name, sigs in self._topics.items()
            if name != NETWORK_TOPIC
            for s in sigs
        }
        self._pickers = [
            (name, operator.itemgetter(*sigs) if len(sigs) > 1 else (lambda v, s=sigs[0]: (v[s],)))
            for name, sigs in self._topics.items()
            if name != NETWORK_TOPIC
        ]
        meta = {
            "source": "pals bridge log",
            "time_base": self.time_base,
            "bitrate_bit_s": self.bitrate,
        }
        if self.period_s:
            meta["sync_period_s"] = self.period_s
        meta.update(metadata)
        self.mcap.add_metadata("gateway_logger", meta)

    # -- per frame -------------------------------------------------------------------------
    def _time(self, wall: float, is_sync: bool) -> float:
        if self._t0_wall is None:
            self._t0_wall = wall
        if self.time_base == "wall" or self._sync_wall is None:
            # (before the first SYNC the sync time base runs on the wall clock too)
            return max(0.0, wall - self._t0_wall)
        base = self._first_sync_s + self._sync_index * self.period_s
        if is_sync:
            t = base
            self._cycle_bits = 0
        else:
            offset = max(wall - self._sync_wall, 0.0)
            # within a cycle: after the frames before it at the bit rate (not the wall-clock
            # offset: a lockstep cycle's wall time is the machine's pace, it varies run to run
            # and would move samples across a report window's edge); once the SYNC stream has
            # stopped for over a second (end of run), the wall clock goes on from the last
            # SYNC, so heartbeats after it do not pile up at one instant
            t = base + (
                offset
                if offset > 1.0
                else min(self._cycle_bits / self.bitrate, 0.999 * self.period_s)
            )
        # strictly increasing (1 us steps where frames pile up at a cycle's end): two identical
        # heartbeats must not look like one frame logged twice
        if t <= self._last_t:
            t = self._last_t + 1e-6
        self._last_t = t
        return t

    def on_message(self, msg: can.Message) -> None:
        wall = msg.timestamp if msg.timestamp else time.time()
        st = self.stats
        st.frames += 1
        fid = msg.arbitration_id
        is_sync = fid == SYNC_COB_ID and not (
            msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id
        )  # a data frame: an RTR on the SYNC's id is none (CiA 301)
        if is_sync:
            self._end_cycle()
            self._sync_index += 1
            if self._sync_wall is None:
                # SYNC 0 keeps its wall-clock offset from the first frame: frames before it
                # (boot-up, heartbeats) stay in order and apart
                self._first_sync_s = self._time(wall, False)
            self._sync_wall = wall
        t = self._time(wall, is_sync)
        data = bytes(msg.data or b"")
        bits = 0 if msg.is_error_frame else frame_bits(len(data), msg.is_extended_id)
        self._cycle_bits += bits
        if st.first_s is None:
            st.first_s = t
        st.last_s = t
        self._bus_load(t, bits)
        # files: every frame, as received (timestamp in the chosen time base); the copies are
        # made only for the writers there are (an MCAP-only logger makes none)
        if self._writers:
            self._to_files(msg, fid, data, t, wall)
        if self.mcap is not None:
            if msg.is_error_frame or len(data) > 8:
                self._flush_batches()  # keep /can/raw in time order
                self.mcap.write_raw_can(
                    t,
                    fid,
                    data,
                    is_extended=msg.is_extended_id,
                    is_error=msg.is_error_frame,
                    channel=self.channel,
                )
            else:
                self._raw.append((t, fid, data, msg.is_extended_id, msg.is_remote_frame, msg.dlc))
                if len(self._raw) >= BATCH_FRAMES:
                    self._flush_batches()
        # decode and count
        if msg.is_error_frame:
            st.rejects["error_frames"] += 1
        elif msg.is_remote_frame:
            st.rejects["non_data"] += 1
        elif msg.is_extended_id:
            st.rejects["extended_id"] += 1
        elif (lengths := self._lengths.get(fid)) is None:
            st.rejects["unknown_id"] += 1
        elif len(data) not in lengths:
            st.rejects["bad_length"] += 1
        else:
            st.per_id[fid] += 1
            if self.mcap is not None:
                self._decode(fid, data, t)
        if self.auto_flush:
            self._maybe_flush()

    def _to_files(self, msg: can.Message, fid: int, data: bytes, t: float, wall: float) -> None:
        def at(stamp: float) -> can.Message:
            return can.Message(
                timestamp=stamp,
                arbitration_id=fid,
                data=data,
                is_extended_id=msg.is_extended_id,
                is_remote_frame=msg.is_remote_frame,
                is_error_frame=msg.is_error_frame,
                dlc=msg.dlc,
            )

        file_msg = at(t) if self.time_base == "sync" else msg
        if self._dated_shift_s is None:
            # ASC, BLF and TRC date their header from the first frame and store times from
            # it: on the sync time base (times from 0) they get the run's time on the wall
            # clock of that frame, so the header gives the day of the run, not 1970-01-01
            self._dated_shift_s = wall - t if self.time_base == "sync" else 0.0
        dated_msg = file_msg
        if self._dated_shift_s and self._dated_writers:
            dated_msg = at(t + self._dated_shift_s)
        for suffix, w in self._writers:
            if suffix == ".trc" and (msg.is_remote_frame or msg.is_error_frame):
                # python-can's TRC writer stores neither (it would warn at every one): counted
                self.stats.trc_left_out += 1
                continue
            w.on_message_received(file_msg if suffix == ".log" else dated_msg)
            if suffix == ".blf" and self.stats.frames == 1:
                _rewrite_blf_header(w)

    def _decode(self, fid: int, data: bytes, t: float) -> None:
        if fid in CYCLE_IDS:
            if fid in self._cycle:
                self.stats.rejects["duplicate_in_cycle"] += 1
                return
            self._cycle[fid] = self.codec.decode(fid, data)
            if self._cycle_time is None:
                self._cycle_time = t
        elif fid == RPDO2:
            self._mode = float(self.codec.decode(fid, data)["mode_of_operation"])
        elif fid == SYNC_COB_ID:
            self._cycle_time = t
            if data:
                self._net_last["sync_counter"] = float(data[0])
        elif fid == NMT_COB_ID or 0x081 <= fid <= 0x0FF or HEARTBEAT_BASE < fid <= 0x77F:
            v = self.codec.decode(fid, data)
            row = dict(self._net_last)
            for k in self._net_last:
                row[k] = math.nan
            row["sync_counter"] = self._net_last["sync_counter"]
            row["rig_io_sample_counter"] = self._net_last["rig_io_sample_counter"]
            row.update({k: float(x) for k, x in v.items() if k in row})
            if HEARTBEAT_BASE < fid:
                # node-ID in the node field: the topic has no node column otherwise
                row["nmt_node_id"] = float(fid - HEARTBEAT_BASE)
            elif 0x081 <= fid <= 0x0FF:
                row["nmt_node_id"] = float(fid - 0x080)
            self.mcap.write(NETWORK_TOPIC, t, row)

    def _end_cycle(self) -> None:
        """Write the finished SYNC cycle's row on every per-cycle topic."""
        if self.mcap is None or self._cycle_time is None:
            self._cycle = {}
            return
        c = self._cycle
        rig = c.get(RIG_TPDO1)
        if rig is not None:
            self._net_last["rig_io_sample_counter"] = float(rig["rig_io_sample_counter"])
        if c:
            vals = dict(self._row_nan)  # every per-cycle topic's signal, NaN until a frame has it
            for fid in CYCLE_IDS:
                got = c.get(fid)
                vals.update(got if got is not None else self._frame_nan[fid])
            vals["mode_of_operation"] = self._mode
            t = self._cycle_time
            rows = self._rows
            for topic, pick in self._pickers:
                rows.setdefault(topic, []).append((t, pick(vals)))
            self.stats.cycles += 1
        self._cycle = {}
        self._cycle_time = None

    def _flush_batches(self) -> None:
        """Write the buffered raw frames and cycle rows through the MCAP writer's block path."""
        if self.mcap is None:
            return
        import numpy as np

        if self._raw:
            n = len(self._raw)
            # payloads of at most 8 bytes; a remote frame's dlc is the length it requests
            times, ids, payloads, extended, remote, dlcs = zip(*self._raw)
            data = np.frombuffer(
                b"".join(d if len(d) == 8 else d.ljust(8, b"\0") for d in payloads), np.uint8
            ).reshape(n, 8)
            rtr = np.array(remote)
            self.mcap.write_raw_can_block(
                np.array(times),
                np.array(ids),
                data,
                np.where(rtr, dlcs, np.fromiter(map(len, payloads), dtype=np.int64, count=n)),
                is_extended=np.array(extended),
                is_remote=rtr,
                channel=self.channel,
            )
            self._raw = []
        for topic, rows in self._rows.items():
            if rows:
                times, values = zip(*rows)
                self.mcap.write_block(topic, np.array(times), np.array(values, dtype=float))
        self._rows = {}
        # into the chunks (a full one goes to the file); the open cycle's row comes at its end,
        # stamped with the cycle's start: hold the frames since then (log-time order)
        self.mcap.write_held(before_s=self._cycle_time)

    def _bus_load(self, t: float, bits: int) -> None:
        st = self.stats
        if st._window_start is None:
            st._window_start = t
        while t - st._window_start >= 1.0:
            st.load_windows.append(st._window_bits / self.bitrate)
            st._window_bits = 0
            st._window_start += 1.0
        st._window_bits += bits

    def _maybe_flush(self) -> None:
        now = time.monotonic()
        if now - self._last_flush < self.flush_interval_s:
            return
        self.flush()

    def flush(self) -> None:
        """Hand everything to the OS: a closed BLF container, flushed text, a closed MCAP chunk."""
        self._last_flush = time.monotonic()
        for suffix, w in self._writers:
            if suffix == ".blf":
                w._flush()  # python-can's BLFWriter closes its open container here
                _rewrite_blf_header(w)
            w.file.flush()
        if self.mcap is not None:
            self._flush_batches()
            self.mcap.flush(before_s=self._cycle_time)  # the open cycle held, as above

    # -- end -------------------------------------------------------------------------------
    def _close_writers(self) -> list[str]:
        errors = []
        for _, w in self._writers:
            try:
                w.stop()
            except Exception as exc:  # noqa: BLE001 - finish the other files regardless
                errors.append(f"{getattr(w, 'file', None)}: {exc}")
        self._writers = []
        if self.mcap is not None:
            try:
                self.mcap.close()
            except Exception as exc:  # noqa: BLE001
                errors.append(f"MCAP: {exc}")
        return errors

    def close(self) -> dict:
        """Finish the last cycle, finalise every file, return the summary (idempotent)."""
        if self._closed:
            return self.summary
        self._closed = True
        if self.mcap is not None:
            try:
                self._end_cycle()
                self._flush_batches()
                self.mcap.add_metadata("gateway_logger_summary", self._summary_fields())
            except Exception as exc:  # noqa: BLE001 - still close the files
                log.error("logger: could not write the last cycle: %s", exc)
        errors = self._close_writers()
        self.summary = self._summary_fields()
        self.summary["files"] = [str(p) for p in self.paths]
        self.summary["close_errors"] = errors
        return self.summary

    def _summary_fields(self) -> dict:
        st = self.stats
        duration = (st.last_s - st.first_s) if st.first_s is not None else 0.0
        windows = list(st.load_windows)
        if st._window_start is not None and st.last_s is not None:
            span = st.last_s - st._window_start
            if span > 0.05:
                windows.append(st._window_bits / self.bitrate / max(span, 1e-9) * 1.0)
        out = {
            "frames": st.frames,
            "duration_s": round(duration, 6),
            "sync_cycles": st.cycles,
            "per_id": {f"0x{k:03X}": v for k, v in sorted(st.per_id.items())},
            "rejects": {
                k: st.rejects.get(k, 0)
                for k in (
                    "unknown_id",
                    "bad_length",
                    "error_frames",
                    "non_data",
                    "extended_id",
                    "duplicate_in_cycle",
                )
            },
            "bus_load": {
                "mean": round(sum(windows) / len(windows), 6) if windows else 0.0,
                "max": round(max(windows), 6) if windows else 0.0,
                "windows_s": 1.0,
                "bitrate_bit_s": self.bitrate,
                "note": "without bit stuffing (lower bound)",
            },
        }
        if any(p.suffix.lower() == ".trc" for p in self.paths):
            out["trc_left_out"] = st.trc_left_out  # remote/error frames not in the .trc file
        return out


def _rewrite_blf_header(w) -> None:
    """Write the BLF file header now (python-can writes it only in ``stop()``).

    The header holds the start time every object's timestamp is relative to: without it a file
    cut short by SIGKILL reads back with timestamps from 0. Rewritten at every flush, it also
    carries the size and object count of what is on disk so far.
    """
    if w.start_timestamp is None or not w.file.seekable():
        return
    pos = w.file.tell()
    w.file.seek(0)
    w._write_header(pos)
    w.file.seek(pos)


def log_bus(
    bus,
    logger: GatewayLogger,
    stop,
    duration_s: float | None = None,
    idle_exit_s: float | None = None,
) -> dict:
    """Receive from ``bus`` into ``logger`` until ``stop`` is set (or duration / idle timeout).

    When ``stop`` is set, the frames the bus has already received are still logged (for at most
    :data:`DRAIN_S`): a logger behind the bus (a loaded machine) keeps the run's last cycles."""
    t0 = time.monotonic()
    last_frame = t0
    try:
        caught_up = getattr(logger, "caught_up", None)
        while not stop.is_set():
            msg = bus.recv(timeout=0.0)
            if msg is None:
                if caught_up is not None:
                    caught_up()
                msg = bus.recv(timeout=0.05)
            now = time.monotonic()
            if msg is not None:
                logger.on_message(msg)
                last_frame = now
            else:
                logger._maybe_flush()
            if duration_s is not None and now - t0 >= duration_s:
                break
            if idle_exit_s is not None and now - last_frame >= idle_exit_s:
                break
        else:
            drain_end = time.monotonic() + DRAIN_S
            while time.monotonic() < drain_end:
                msg = bus.recv(timeout=0)
                if msg is None:
                    break
                logger.on_message(msg)
    finally:
        summary = logger.close()
    return summary


# --------------------------------------------------------------------------------------------
# t = 0 at the road's start
# --------------------------------------------------------------------------------------------
#: ``start_at`` of :func:`make_logger`: "first-frame" (t = 0 at the first frame received) or
#: "enabled" (t = 0 at the road's start, :class:`RoadStartLogger`)
START_AT = ("first-frame", "enabled")


def operation_enabled(data: bytes) -> bool:
    """A drive TPDO1 payload whose CiA 402 statusword (bytes 0-1) says OPERATION ENABLED."""
    if len(data) < 2:
        return False
    return (int.from_bytes(data[:2], "little") & 0x6F) == 0x27


class RoadStartLogger:
    """Bus files whose t = 0 is the road's start; what came before it in a startup log.

    The drive starts its plant and the road at the first SYNC after which it is in OPERATION
    ENABLED (``DriveConfig.road_start``), and says so in the TPDO1 it sends right after that
    SYNC. That SYNC opens ``main``'s files, so their first frame, t = 0 of every reader (and of
    the SYNC-count time base), is the road's start, as t = 0 of ``pals simulate``. Frames
    before it (boot-up, NMT, heartbeats, the enabling sequence) go to ``startup``, on its own
    axis: no frame is lost, and no file needs a negative time stamp (candump readers and MCAP's
    unsigned log times have none). The frames of the current SYNC cycle are held until its
    TPDO1 shows whether this cycle is the road's start (at most ``max_cycle_frames``).

    ``progress_path``: a small JSON file (frames, controlled cycles, controlled time [s], every
    SYNC received) rewritten at each flush, for ``pals bridge run``'s progress line and for a
    lockstep controller that keeps pace with this logger (``controller_node.LoggerPace``).
    """

    def __init__(
        self,
        main: GatewayLogger,
        startup: GatewayLogger,
        progress_path: str | os.PathLike | None = None,
        max_cycle_frames: int = 4096,
    ):
        self.main = main
        self.startup = startup
        main.auto_flush = startup.auto_flush = False  # flushed together, on this one's interval
        self.period_s = main.period_s
        self.progress_path = Path(progress_path) if progress_path else None
        self.max_cycle_frames = int(max_cycle_frames)
        self.started = False
        self.frames = 0
        self.syncs = 0  # SYNCs since the road's start (controlled cycles)
        self.syncs_seen = 0  # every SYNC received, the startup log's too
        self._pending: list[can.Message] = []  # this cycle's frames, SYNC first
        self._last_flush = time.monotonic()
        self._progress_frames = -1  # frames at the last progress write
        self._progress_at = 0.0  # its time.monotonic()
        self.summary: dict | None = None

    @property
    def stats(self) -> LoggerStats:
        return self.main.stats

    def caught_up(self) -> None:
        """Nothing queued on the bus: the progress as it is now (at most every 10 ms), so that
        a lockstep controller waiting for this logger goes on without waiting for a flush."""
        if self.frames != self._progress_frames and time.monotonic() - self._progress_at >= 0.01:
            self._write_progress()

    def on_message(self, msg: can.Message) -> None:
        self.frames += 1
        fid = msg.arbitration_id
        plain = not (msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id)
        if plain and fid == SYNC_COB_ID:
            self.syncs_seen += 1
        if self.frames - self._progress_frames >= PROGRESS_FRAMES:
            self._write_progress()  # behind the bus: the count between flushes too
        if self.started:
            if plain and fid == SYNC_COB_ID:
                self.syncs += 1
            self.main.on_message(msg)
            self._maybe_flush()
            return
        if plain and fid == SYNC_COB_ID:
            self._release()
            self._pending = [msg]
        elif plain and fid == TPDO1 and operation_enabled(bytes(msg.data or b"")):
            self.started = True
            for m in self._pending + [msg]:
                self._to_main(m)
            self._pending = []
            log.info(
                "logger: road start (drive operation enabled): t = 0 of %s",
                ", ".join(str(p) for p in self.main.paths),
            )
        elif self._pending:
            self._pending.append(msg)
            if len(self._pending) > self.max_cycle_frames:
                self._release()
        else:
            self.startup.on_message(msg)
        self._maybe_flush()

    def _to_main(self, msg: can.Message) -> None:
        if msg.arbitration_id == SYNC_COB_ID and not (
            msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id
        ):
            self.syncs += 1
        self.main.on_message(msg)

    def _release(self) -> None:
        for m in self._pending:
            self.startup.on_message(m)
        self._pending = []

    def _maybe_flush(self) -> None:
        if time.monotonic() - self._last_flush >= self.main.flush_interval_s:
            self.flush()

    def progress(self) -> dict:
        """Frames received, controlled cycles and controlled time [s] so far."""
        return {
            "frames": self.frames,
            "started": self.started,
            "cycles": self.syncs,
            "controlled_s": round(self.syncs * (self.period_s or 0.0), 6),
            "syncs_seen": self.syncs_seen,
        }

    def flush(self) -> None:
        self._last_flush = time.monotonic()
        self.startup.flush()
        self.main.flush()
        self._write_progress()

    def _write_progress(self) -> None:
        self._progress_frames, self._progress_at = self.frames, time.monotonic()
        if self.progress_path is None:
            return
        tmp = self.progress_path.with_name(self.progress_path.name + ".partial")
        try:
            tmp.write_text(json.dumps(self.progress()) + "\n")
            tmp.replace(self.progress_path)
        except OSError as exc:  # progress is a convenience; the logs are what matters
            log.debug("progress file: %s", exc)

    def close(self) -> dict:
        if self.summary is not None:
            return self.summary
        try:
            self._release()
        except OSError as exc:  # (a full disk) the files must still be finalised
            log.error("logger: could not write the last startup frames: %s", exc)
        startup = self.startup.close()
        self.summary = dict(self.main.close())
        self.summary["start_at"] = "enabled"
        self.summary["road_started"] = self.started
        self.summary["startup"] = startup
        if not self.started:
            log.warning(
                "logger: the drive never reported operation enabled; every frame is in %s",
                ", ".join(str(p) for p in self.startup.paths),
            )
        self._write_progress()
        return self.summary


def make_logger(
    outputs, *, start_at: str = "first-frame", startup_outputs=(), progress_path=None, **kwargs
):
    """The gateway logger for ``outputs``: t = 0 at the first frame, or (``start_at="enabled"``)
    at the road's start with the frames before it in ``startup_outputs``."""
    if start_at not in START_AT:
        raise ConfigError(f"start-at must be one of {', '.join(START_AT)}, got {start_at!r}")
    if start_at == "first-frame":
        return GatewayLogger(outputs, **kwargs)
    if not startup_outputs:
        raise ConfigError(
            "--start-at enabled needs a --startup-out file for the frames before the road's start"
        )
    main = GatewayLogger(outputs, **kwargs)
    try:
        kw = dict(kwargs)
        kw["metadata"] = {**(kw.get("metadata") or {}), "part": "startup"}
        startup = GatewayLogger(startup_outputs, **kw)
    except BaseException:
        main.close()
        raise
    return RoadStartLogger(main, startup, progress_path)
