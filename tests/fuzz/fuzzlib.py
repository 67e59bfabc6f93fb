"""Seed corpus, mutations and outcome classes for fuzzing every pals log reader.

Shared by the hypothesis property tests (``tests/fuzz/test_fuzz_*.py``), the mutation-count
driver (``bench/fuzz/run.py``) and the atheris targets (``bench/fuzz/targets.py``).

Formats: ``mcap`` (``can_bridge.logfiles.read_mcap`` + ``load_log``), the CAN logs ``log``
(candump ``-L``), ``asc``, ``blf``, ``trc`` (``can_bridge.logfiles.read_can_log`` +
``load_log``), and ``dbc`` (the vectorized decoder ``can_bridge.decode.decode_frames`` on frames
built from the input bytes).

Outcome of one input (:func:`classify`): ``clean`` (no problem line), ``partial`` (every loss
named), ``rejected`` (one clear :class:`analysis.errors.PalsError` line: ``error: ...``, exit 2),
``crash`` (any other exception, or a broken invariant: non-finite or decreasing times, counts
that do not add up), ``hang`` (over the caller's time limit).
"""

from __future__ import annotations

import os
import random
import stat
import struct
import sys
import tempfile
import traceback
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))
if str(REPO / "tests") not in sys.path:
    sys.path.insert(0, str(REPO / "tests"))

FORMATS = ("mcap", "log", "asc", "blf", "trc", "dbc")
OUTCOMES = ("clean", "partial", "rejected", "crash", "hang")

MCAP_MAGIC = b"\x89MCAP0\r\n"


# ================================================================================ seed corpus


def rig_text(n_cycles: int) -> bytes:
    """candump ``-L`` text of ``n_cycles`` 200 Hz SYNC periods of the rig bus (tests/make_files)."""
    import make_files

    return make_files.rig_small_text(n_cycles)


def _frames(n_cycles: int):
    from can_bridge.logfiles.candump import parse_candump_bytes

    return parse_candump_bytes(rig_text(n_cycles)).frames


def _write_can(frames, suffix: str, **blf) -> bytes:
    from can_bridge.logfiles import write_frames

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / f"seed.{suffix}"
        if suffix == "blf" and blf:
            import can

            w = can.BLFWriter(str(p), channel=1, **blf)
            for m in frames.to_messages():
                m.channel = None
                w.on_message_received(m)
            w.stop()
        else:
            write_frames(frames, p)
        return p.read_bytes()


def _gateway_mcap(frames, chunk_bytes: int) -> bytes:
    """What ``pals bridge log`` writes: raw frames + per-cycle decoded topics, small chunks."""
    from can_bridge.logger import GatewayLogger

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "seed.mcap"
        lg = GatewayLogger([p], mcap_chunk_bytes=chunk_bytes)
        for m in frames.to_messages():
            lg.on_message(m)
        lg.close()
        return p.read_bytes()


def _simulate_mcap(chunk_bytes: int, compression: str, n_samples: int) -> bytes:
    """What ``pals simulate`` writes (every schema topic, block writes), without running Drake."""
    from analysis import schema
    from can_bridge.logfiles import McapLogWriter

    rng = np.random.default_rng(7)
    t = np.arange(n_samples) * 1e-3
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "seed.mcap"
        with McapLogWriter(p, chunk_size=chunk_bytes, compression=compression) as w:
            w.add_metadata("pals", {"scheme": "torque", "road": "harmonic"})
            for topic in schema.TOPICS:
                w.add_topic(topic)
                w.write_block(topic.name, t, rng.normal(size=(t.size, len(topic.signals))))
        return p.read_bytes()


def seeds(fmt: str) -> list[bytes]:
    """Real files of format ``fmt`` made by the project's own writers (small: fuzzing is per
    byte)."""
    if fmt == "log":
        return [rig_text(20), rig_text(60)]
    if fmt == "mcap":
        f = _frames(40)
        return [
            _gateway_mcap(f, 2048),
            _simulate_mcap(4096, "zstd", 60),
            _simulate_mcap(3000, "none", 40),
            _simulate_mcap(4096, "lz4", 60),
        ]
    if fmt in ("asc", "trc"):
        return [_write_can(_frames(20), fmt), _write_can(_frames(60), fmt)]
    if fmt == "blf":
        f = _frames(40)
        # uncompressed containers, so mutations reach the objects inside; and zlib ones
        return [
            _write_can(f, "blf", compression_level=0, max_container_size=1024),
            _write_can(f, "blf", max_container_size=2048),
        ]
    if fmt == "dbc":
        # frames packed as 13-byte records (id u16, dlc u8, flags u8, 8 data bytes, 1 pad),
        # the fuzzed bytes of the decoder target
        f = _frames(20)
        return [frames_to_records(f)]
    raise ValueError(f"unknown fuzz format {fmt!r}")


# ================================================================================ record layout


def boundaries(fmt: str, data: bytes) -> list[int]:
    """Byte offsets where the format's own units end: lines (text), records/chunks (MCAP),
    objects/containers (BLF), 13-byte records (dbc). Truncating there is the realistic cut."""
    if fmt in ("log", "asc", "trc"):
        return [i + 1 for i, b in enumerate(data) if b == 10]
    if fmt == "mcap":
        return [end for _, _, end in mcap_records(data)]
    if fmt == "blf":
        return [end for _, end in blf_objects(data)]
    if fmt == "dbc":
        return list(range(13, len(data) + 1, 13))
    return []


def mcap_records(data: bytes) -> list[tuple[int, int, int]]:
    """(opcode, start, end) of the top-level MCAP records (stops at the first that overruns)."""
    out = []
    pos = len(MCAP_MAGIC)
    while pos + 9 <= len(data):
        op, length = struct.unpack_from("<BQ", data, pos)
        end = pos + 9 + length
        if end > len(data):
            break
        out.append((op, pos, end))
        pos = end
    return out


def blf_objects(data: bytes) -> list[tuple[int, int]]:
    """(start, end) of the top-level BLF objects (containers)."""
    out = []
    if len(data) < 8:
        return out
    pos = struct.unpack_from("<I", data, 4)[0]
    while pos + 16 <= len(data) and data[pos : pos + 4] == b"LOBJ":
        size = struct.unpack_from("<I", data, pos + 8)[0]
        if size < 16:
            break
        end = pos + size + size % 4
        if pos + size > len(data):
            break
        out.append((pos, min(end, len(data))))
        pos = end
    return out


def frames_to_records(frames) -> bytes:
    out = bytearray()
    for i in range(len(frames)):
        out += (
            struct.pack(
                "<HBB",
                int(frames.arbitration_id[i]) & 0xFFFF,
                int(frames.dlc[i]),
                int(frames.flags[i]),
            )
            + frames.data[i].tobytes()
            + b"\0"
        )
    return bytes(out)


def records_to_frames(data: bytes):
    """Frames from 13-byte records, every field as the bytes say (dlc up to 255 clipped to 8,
    identifiers up to 0xFFFF: outside the 11-bit space too)."""
    from can_bridge.decode import Frames

    n = len(data) // 13
    a = np.frombuffer(data[: 13 * n], np.uint8).reshape(n, 13)
    ids = a[:, 0].astype(np.uint32) | (a[:, 1].astype(np.uint32) << 8)
    dlc = np.minimum(a[:, 2], 8)
    payload = a[:, 4:12].copy()
    payload[np.arange(8)[None, :] >= dlc[:, None]] = 0
    t = np.arange(n) * 1e-3
    return Frames(t, ids, dlc, payload, a[:, 3] & 0x0F)


# ================================================================================ mutations


def truncate(data: bytes, at: int) -> bytes:
    return data[: max(0, min(at, len(data)))]


def bit_flips(data: bytes, rng: random.Random, n: int = 1) -> bytes:
    if not data:
        return data
    b = bytearray(data)
    for _ in range(n):
        i = rng.randrange(len(b))
        b[i] ^= 1 << rng.randrange(8)
    return bytes(b)


def random_bytes(data: bytes, rng: random.Random, n: int = 4) -> bytes:
    if not data:
        return data
    b = bytearray(data)
    i = rng.randrange(len(b))
    b[i : i + n] = bytes(rng.randrange(256) for _ in range(n))
    return bytes(b)


def _units(fmt: str, data: bytes) -> list[tuple[int, int]]:
    """(start, end) of the records a duplicate/reorder mutation moves."""
    if fmt in ("log", "asc", "trc"):
        ends = boundaries(fmt, data)
        starts = [0] + ends[:-1]
        return list(zip(starts, ends))
    if fmt == "mcap":
        return [(s, e) for _, s, e in mcap_records(data)]
    if fmt == "blf":
        return blf_objects(data)
    if fmt == "dbc":
        return [(i, i + 13) for i in range(0, len(data) - 12, 13)]
    return []


def duplicate_record(fmt: str, data: bytes, rng: random.Random) -> bytes:
    units = _units(fmt, data)
    if not units:
        return data
    s, e = rng.choice(units)
    return data[:e] + data[s:e] + data[e:]


def reorder_records(fmt: str, data: bytes, rng: random.Random) -> bytes:
    units = _units(fmt, data)
    if len(units) < 2:
        return data
    i, j = sorted(rng.sample(range(len(units)), 2))
    (s1, e1), (s2, e2) = units[i], units[j]
    return data[:s1] + data[s2:e2] + data[e1:s2] + data[s1:e1] + data[e2:]


def time_backwards(fmt: str, data: bytes, rng: random.Random) -> bytes:
    """Make one timestamp earlier than those before it."""
    if fmt == "log":
        lines = data.split(b"\n")
        k = rng.randrange(1, max(2, len(lines) - 1))
        line = lines[k] if k < len(lines) else b""
        if line.startswith(b"(") and b")" in line:
            stamp = line[1 : line.index(b")")]
            try:
                new = float(stamp) - rng.choice([0.001, 1.0, 1e6, float(stamp)])
                lines[k] = b"(%.6f" % new + line[line.index(b")") :]
            except ValueError:
                pass
        return b"\n".join(lines)
    if fmt in ("asc", "trc"):
        return reorder_records(fmt, data, rng)
    if fmt == "blf":
        # the timestamp (u64, 10 us or 1 ns units) of an uncompressed CAN_MESSAGE object
        b = bytearray(data)
        hits = [
            m
            for m in range(0, len(b) - 32)
            if b[m : m + 4] == b"LOBJ" and struct.unpack_from("<I", b, m + 12)[0] in (1, 86)
        ]
        if hits:
            m = rng.choice(hits)
            struct.pack_into("<Q", b, m + 24, rng.choice([0, 1, 2**40]))
        return bytes(b)
    if fmt == "mcap":
        # reordering whole chunks puts later samples first
        return reorder_records(fmt, data, rng)
    return data


def huge_length(fmt: str, data: bytes, rng: random.Random) -> bytes:
    """Put a huge value in one of the format's length/count fields."""
    b = bytearray(data)
    huge = rng.choice([2**31 - 1, 2**32 - 1, 2**63 - 1, 2**64 - 1, 10**9])
    if fmt == "mcap":
        recs = mcap_records(data)
        if not recs:
            return data
        op, s, e = rng.choice(recs)
        field = rng.choice(["record", "inner"])
        if field == "record":
            struct.pack_into("<Q", b, s + 1, huge)
        elif op == 0x06 and e - s > 9 + 28 + 4:  # chunk: uncompressed size / compression / records
            which = rng.choice([16, 28, "records"])
            if which == 16:
                struct.pack_into("<Q", b, s + 9 + 16, huge)
            elif which == 28:
                struct.pack_into("<I", b, s + 9 + 28, huge & 0xFFFFFFFF)
            else:
                clen = struct.unpack_from("<I", b, s + 9 + 28)[0]
                off = s + 9 + 32 + clen
                if off + 8 <= e:
                    struct.pack_into("<Q", b, off, huge)
        elif e - s > 9 + 4:  # a string/bytes length inside the record body
            off = s + 9 + rng.randrange(0, min(8, e - s - 13))
            struct.pack_into("<I", b, off, huge & 0xFFFFFFFF)
        return bytes(b)
    if fmt == "blf":
        objs = blf_objects(data)
        choice = rng.randrange(3)
        if choice == 0 or not objs:
            if len(b) >= 8:
                struct.pack_into("<I", b, 4, huge & 0xFFFFFFFF)  # file header size
        else:
            s, _ = rng.choice(objs)
            if choice == 1:
                struct.pack_into("<I", b, s + 8, huge & 0xFFFFFFFF)  # object size
            elif s + 40 <= len(b):
                struct.pack_into("<I", b, s + 36, huge & 0xFFFFFFFF)  # container uncompressed size
        return bytes(b)
    if fmt == "log":
        lines = data.split(b"\n")
        k = rng.randrange(len(lines))
        if b"#" in lines[k]:
            lines[k] = lines[k] + b"00" * rng.choice([1, 5, 100, 5000])
        return b"\n".join(lines)
    if fmt in ("asc", "trc"):
        # the DLC column of a frame line made large (asc "d 8", trc "8" before the data)
        text = data.split(b"\n")
        k = rng.randrange(len(text))
        for pat in (b" d 8 ", b" d 6 ", b" d 7 ", b" d 0 ", b" 8 ", b" 6 ", b" 7 "):
            if pat in text[k]:
                wrong = str(rng.choice([9, 15, 64, 255, 99999])).encode()
                text[k] = text[k].replace(pat, pat[:-2] + wrong + b" ", 1)
                break
        return b"\n".join(text)
    if fmt == "dbc":
        if len(b) >= 13:
            i = 13 * rng.randrange(len(b) // 13)
            b[i + 2] = rng.choice([9, 15, 64, 255])
        return bytes(b)
    return data


def wrong_length(fmt: str, data: bytes, rng: random.Random) -> bytes:
    """A frame or record whose length does not match its content."""
    if fmt == "log":
        lines = data.split(b"\n")
        k = rng.randrange(len(lines))
        if b"#" in lines[k]:
            cut = rng.choice([1, 2, 3])
            lines[k] = lines[k][:-cut] if rng.random() < 0.5 else lines[k] + b"A" * cut
        return b"\n".join(lines)
    if fmt in ("mcap", "blf"):
        b = bytearray(data)
        units = mcap_records(data) if fmt == "mcap" else [(0,) + u for u in blf_objects(data)]
        if not units:
            return data
        _, s, e = rng.choice(units)
        off, fmt_ = (s + 1, "<Q") if fmt == "mcap" else (s + 8, "<I")
        (old,) = struct.unpack_from(fmt_, b, off)
        struct.pack_into(fmt_, b, off, max(0, old + rng.choice([-9, -4, -1, 1, 3, 8, 100])))
        return bytes(b)
    if fmt == "dbc":
        b = bytearray(data)
        if len(b) >= 13:
            i = 13 * rng.randrange(len(b) // 13)
            b[i + 2] = rng.randrange(9)
        return bytes(b)
    return huge_length(fmt, data, rng)


def insert_garbage_line(fmt: str, data: bytes, rng: random.Random) -> bytes:
    ends = boundaries(fmt, data) if fmt in ("log", "asc", "trc") else []
    at = rng.choice(ends) if ends else rng.randrange(len(data) + 1)
    junk = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 80)))
    return data[:at] + junk + b"\n" + data[at:]


MUTATIONS = (
    "truncate_boundary",
    "truncate_random",
    "bit_flip",
    "bit_flips",
    "random_bytes",
    "wrong_length",
    "duplicate",
    "reorder",
    "time_backwards",
    "huge_length",
    "garbage_line",
    "splice",
)


def mutate(fmt: str, data: bytes, rng: random.Random, kind: str | None = None) -> tuple[str, bytes]:
    """One mutant of ``data`` (kind random unless given) -> (kind, bytes)."""
    kind = kind or rng.choice(MUTATIONS)
    if kind == "truncate_boundary":
        b = boundaries(fmt, data)
        # at a boundary, or a few bytes either side of it (inside the next/previous record)
        at = (rng.choice(b) if b else len(data)) + rng.choice([0, 0, -1, 1, -9, 9])
        return kind, truncate(data, at)
    if kind == "truncate_random":
        return kind, truncate(data, rng.randrange(len(data) + 1))
    if kind == "bit_flip":
        return kind, bit_flips(data, rng, 1)
    if kind == "bit_flips":
        return kind, bit_flips(data, rng, rng.randrange(2, 32))
    if kind == "random_bytes":
        return kind, random_bytes(data, rng, rng.choice([1, 2, 4, 8, 16]))
    if kind == "wrong_length":
        return kind, wrong_length(fmt, data, rng)
    if kind == "duplicate":
        return kind, duplicate_record(fmt, data, rng)
    if kind == "reorder":
        return kind, reorder_records(fmt, data, rng)
    if kind == "time_backwards":
        return kind, time_backwards(fmt, data, rng)
    if kind == "huge_length":
        return kind, huge_length(fmt, data, rng)
    if kind == "garbage_line":
        return kind, insert_garbage_line(fmt, data, rng)
    if kind == "splice":  # two mutations in a row
        _, once = mutate(fmt, data, rng, rng.choice(MUTATIONS[:-1]))
        return kind, mutate(fmt, once, rng, rng.choice(MUTATIONS[:-1]))[1]
    raise ValueError(kind)


def mutant(fmt: str, seed_files: list[bytes], index: int, base_seed: int = 0) -> tuple[str, bytes]:
    """The ``index``-th mutant of a format: deterministic, so a worker process can rebuild it."""
    rng = random.Random(f"{fmt}:{base_seed}:{index}")
    data = seed_files[index % len(seed_files)]
    return mutate(fmt, data, rng)


# ================================================================================ special files


def special_paths(directory: Path, fmt: str) -> dict[str, Path]:
    """An empty file, a directory and a FIFO (nobody writes to it), all named like the format."""
    suffix = "." + (fmt if fmt != "dbc" else "log")
    empty = directory / f"empty{suffix}"
    empty.write_bytes(b"")
    d = directory / f"dir{suffix}"
    d.mkdir(exist_ok=True)
    fifo = directory / f"fifo{suffix}"
    if not fifo.exists():
        os.mkfifo(fifo)
    return {"empty": empty, "directory": d, "fifo": fifo}


# ================================================================================ one input


@dataclass
class Outcome:
    kind: str  # one of OUTCOMES
    detail: str = ""


class Garbage(AssertionError):
    """A result that breaks an invariant of the readers (counts, sample times)."""


#: The parts of a decoded log's "total": decoded or rejected, or dropped before decoding (a
#: frame repeated within 0.1 ms, a frame of another interface).
TOTAL_PARTS = ("decoded", "unknown_id", "bad_length", "non_data", "repeated", "other_channels")


def _check_frames_result(decoded) -> None:
    c = decoded.counts
    if sum(c.get(k, 0) for k in TOTAL_PARTS) != c["total"]:
        raise Garbage(f"counts do not add up: {c}")
    for name, sig in decoded.messages.items():
        t = sig["time_s"]
        if not np.all(np.isfinite(t)):
            raise Garbage(f"{name}: non-finite timestamps decoded")


def _check_loaded(loaded) -> None:
    for topic, df in loaded.topics.items():
        t = df["time_s"].to_numpy()
        if not np.all(np.isfinite(t)):
            raise Garbage(f"{topic}: non-finite sample times")
        if t.size > 1 and np.any(np.diff(t) < 0):
            raise Garbage(f"{topic}: sample times decrease")


def read_path(fmt: str, path: Path) -> str:
    """Run every reader of ``fmt`` on ``path``: 'clean' or 'partial', or raise."""
    from analysis.report import measure_log
    from can_bridge.logfiles import load_log

    problems: list[str] = []
    if fmt == "mcap":
        from can_bridge.logfiles import read_mcap

        mlog = read_mcap(path)
        problems += mlog.warnings
    elif fmt == "dbc":
        from can_bridge.decode import decode_frames

        frames = records_to_frames(Path(path).read_bytes())
        res = decode_frames(frames)
        c = res.counts
        if c["decoded"] + c["unknown_id"] + c["bad_length"] + c["non_data"] != c["total"]:
            raise Garbage(f"counts do not add up: {c}")
        return "partial" if res.problems else "clean"
    else:
        from can_bridge.logfiles import read_can_log

        decoded = read_can_log(path)
        _check_frames_result(decoded)
        problems += decoded.problems
    # what `pals report` does with one log: load, align, derive, every metric
    rep = measure_log(load_log(str(path)), None)
    _check_loaded(rep.loaded)
    for key, value in rep.metrics.items():
        if value is not None and not isinstance(value, (int, float)):
            raise Garbage(f"metric {key} is {value!r}")
    problems += rep.warnings
    return "partial" if problems else "clean"


def classify(fmt: str, path: Path) -> Outcome:
    """Outcome of reading ``path`` as ``fmt`` (no time limit here: see :func:`guarded_read`)."""
    from analysis.errors import PalsError

    try:
        return Outcome(read_path(fmt, path))
    except PalsError as exc:
        msg = str(exc)
        if not msg or "\n" in msg or "Traceback" in msg:
            return Outcome("crash", f"error message is not one clear line: {msg!r}")
        return Outcome("rejected", msg)
    except Garbage as exc:
        return Outcome("crash", f"garbage: {exc}")
    except RecursionError as exc:
        return Outcome("crash", f"RecursionError: {exc}")
    except MemoryError:
        return Outcome("crash", "MemoryError (over the memory limit)")
    except Exception as exc:  # noqa: BLE001 - this is what a fuzzer is for
        tb = traceback.extract_tb(exc.__traceback__)
        where = next(
            (
                f"{Path(f.filename).name}:{f.lineno}"
                for f in reversed(tb)
                if f.filename.startswith(str(REPO)) or "site-packages" not in f.filename
            ),
            f"{Path(tb[-1].filename).name}:{tb[-1].lineno}" if tb else "?",
        )
        return Outcome("crash", f"{type(exc).__name__} at {where}: {str(exc)[:200]}")


def classify_bytes(fmt: str, data: bytes, directory: Path) -> Outcome:
    suffix = "." + (fmt if fmt != "dbc" else "bin")
    p = Path(directory) / f"input{suffix}"
    p.write_bytes(data)
    return classify(fmt, p)


def is_fifo(path: Path) -> bool:
    try:
        return stat.S_ISFIFO(os.stat(path).st_mode)
    except OSError:
        return False


__all__ = [
    "FORMATS",
    "OUTCOMES",
    "MUTATIONS",
    "seeds",
    "mutate",
    "mutant",
    "boundaries",
    "classify",
    "classify_bytes",
    "special_paths",
    "Outcome",
    "read_path",
    "is_fifo",
    "mcap_records",
    "blf_objects",
    "zlib",
]
