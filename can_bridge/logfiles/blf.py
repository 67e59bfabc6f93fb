"""Vector BLF read through python-can, damaged files included: a truncated BLF yields every
complete object container; a container python-can would hang on or inflate without bound
(found by fuzzing) ends the read there, with a problem line saying so."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path
from typing import Iterable

from analysis.errors import LogFormatError


def _blf_complete_length(path: Path) -> tuple[int, int]:
    """(bytes up to the end of the last complete BLF object, file size)."""
    size = path.stat().st_size
    with open(path, "rb") as fh:
        head = fh.read(8)
        if len(head) < 8 or head[:4] != b"LOGG":
            raise LogFormatError(f"{path}: not a BLF file (no LOGG signature)")
        (header_size,) = struct.unpack_from("<I", head, 4)
        pos = header_size
        while pos + 16 <= size:
            fh.seek(pos)
            obj = fh.read(16)
            if obj[:4] != b"LOBJ":
                break
            (obj_size,) = struct.unpack_from("<I", obj, 8)
            if obj_size < 16:
                break
            end = pos + obj_size + obj_size % 4
            if end > size + obj_size % 4 or pos + obj_size > size:
                break
            pos = min(end, size)
    return pos, size


#: Largest decompressed BLF container accepted [bytes] (writers use 128 KiB; a zlib bomb stops
#: here).
BLF_MAX_CONTAINER_BYTES = 64 << 20


def _blf_first_bad_container(path: Path, end: int) -> tuple[int, str] | None:
    """(offset, reason) of the first object container, before byte ``end``, that python-can's
    BLFReader must not see, else None.

    Its inner-object loop never advances past an object whose size is below the 16-byte object
    header (size 0: the same object forever, a hang that fills memory; found by atheris), and
    it decompresses a container without bound. This walks the inner objects the way it does
    (objects may continue into the next container) and stops at the first such container.
    """
    with open(path, "rb") as fh:
        head = fh.read(8)
        pos = struct.unpack_from("<I", head, 4)[0] if len(head) >= 8 else end
        tail = b""
        while pos + 16 <= end:
            fh.seek(pos)
            obj = fh.read(16)
            (obj_size,) = struct.unpack_from("<I", obj, 8)
            (obj_type,) = struct.unpack_from("<I", obj, 12)
            if obj_size < 16:
                break  # _blf_complete_length ends the file here
            body = fh.read(obj_size - 16)
            here = pos
            pos += obj_size + obj_size % 4
            if obj_type != 10 or len(body) < 16:  # LOG_CONTAINER (method u16, 6 pad, size u32 ...)
                continue
            (method,) = struct.unpack_from("<H", body, 0)
            if method == 0:
                data = body[16:]
            elif method == 2:
                z = zlib.decompressobj()
                try:
                    data = z.decompress(body[16:], BLF_MAX_CONTAINER_BYTES)
                except zlib.error as exc:
                    return here, f"container does not decompress: {exc}"
                if z.unconsumed_tail:
                    return here, f"container inflates beyond {BLF_MAX_CONTAINER_BYTES} bytes"
            else:
                continue  # python-can skips unknown compression methods itself
            data = tail + data
            i = 0
            while True:
                j = data.find(b"LOBJ", i, i + 8)
                if j < 0:
                    break  # python-can stops (or raises) here: no hang
                if j + 16 > len(data):
                    i = j
                    break
                (size,) = struct.unpack_from("<I", data, j + 8)
                if size < 16:
                    return here, f"an object declares {size} bytes, less than its header"
                if j + size > len(data):
                    i = j
                    break
                i = j + size
            tail = data[i:]
    return None


def open_blf(path: Path) -> tuple[Iterable, list[str]]:
    import io

    import can

    complete, size = _blf_complete_length(path)
    problems = []
    bad = _blf_first_bad_container(path, complete)
    if bad is not None:
        complete = bad[0]
        problems.append(
            f"{path}: corrupt BLF object container at byte {bad[0]} ({bad[1]}): "
            f"reading stopped there, {size - bad[0]} bytes ignored"
        )
    with open(path, "rb") as fh:
        head = fh.read(32)
    declared = struct.unpack_from("<Q", head, 16)[0] if len(head) >= 24 else 0  # file size
    if complete == size and declared > size:
        # cut exactly at a container boundary: only the header's file size tells (bench/fuzz)
        problems.append(
            f"{path}: truncated BLF, the header gives {declared} bytes, the file has "
            f"{size}: the containers after byte {size} are lost"
        )
    if complete < size:
        if bad is None:
            problems.append(
                f"{path}: truncated BLF, {size - complete} bytes after the last "
                f"complete object container ignored"
            )
        with open(path, "rb") as fh:
            buf = io.BytesIO(fh.read(complete))
        return can.BLFReader(buf), problems
    return can.BLFReader(str(path)), problems
