"""Read and write LCM log files, plain (.lcmlog) or zstd-compressed (.lcmlog.zst).

    python tools/lcmlog.py runs/demos/put_the_bowl_on_the_plate/000003.lcmlog.zst   # list channels
    zstd -dc x.lcmlog.zst > x.lcmlog && lcm-logplayer x.lcmlog                       # replay

The format is LCM's own (what lcm-logger writes and lcm-logplayer reads): per event
a sync word 0xEDA1DA01, the event number (int64), a timestamp in us (int64), the
channel length and data length (int32), the channel name and the data, big-endian.
Reading streams; a truncated or corrupt file yields every complete event before
the damage and then reports where it stopped (LogDamage), never silently.
"""
from __future__ import annotations

import io
import os
import struct
import sys
import tempfile
from dataclasses import dataclass
from typing import Iterator

import zstandard

SYNC = 0xEDA1DA01
_HEADER = struct.Struct(">IqqII")  # sync, event number, utime, channel length, data length
MAX_CHANNEL_BYTES = 256
MAX_DATA_BYTES = 64 << 20


@dataclass
class Event:
    eventnum: int
    utime: int       # us
    channel: str
    data: bytes


class LogDamage(Exception):
    """The log ends in a truncated or corrupt event; everything before it was read."""


class _ZstReader:
    """Streaming zstd decompression that notices a cut-off frame (stream_reader does not)."""

    def __init__(self, path: str):
        self.f = open(path, "rb")
        self.d = zstandard.ZstdDecompressor().decompressobj()
        self.buf = bytearray()
        self.in_frame = False

    def read(self, n: int) -> bytes:
        while len(self.buf) < n:
            chunk = self.f.read(1 << 16)
            if not chunk:
                if self.in_frame:
                    raise zstandard.ZstdError("compressed stream ends inside a frame (truncated file)")
                break
            while chunk:
                self.in_frame = True
                self.buf += self.d.decompress(chunk)
                if not self.d.eof:
                    break
                chunk, self.in_frame = self.d.unused_data, False  # next frame, if any
                self.d = zstandard.ZstdDecompressor().decompressobj()
        out = bytes(self.buf[:n])
        del self.buf[:n]
        return out

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.f.close()


def _open(path: str):
    return _ZstReader(path) if path.endswith(".zst") else open(path, "rb")


def read(path: str) -> Iterator[Event]:
    """Yields the events of a log in order; raises LogDamage at a truncated/corrupt end."""
    with _open(path) as f:
        offset = 0
        while True:
            try:
                head = f.read(_HEADER.size)
            except zstandard.ZstdError as e:
                raise LogDamage(f"{path}: compressed stream is corrupt after byte {offset}: {e}") from None
            if not head:
                return
            if len(head) < _HEADER.size:
                raise LogDamage(f"{path}: truncated event header at byte {offset}")
            sync, num, utime, clen, dlen = _HEADER.unpack(head)
            if sync != SYNC or clen > MAX_CHANNEL_BYTES or dlen > MAX_DATA_BYTES:
                raise LogDamage(f"{path}: corrupt event header at byte {offset}")
            try:
                body = f.read(clen + dlen)
            except zstandard.ZstdError as e:
                raise LogDamage(f"{path}: compressed stream is corrupt after byte {offset}: {e}") from None
            if len(body) < clen + dlen:
                raise LogDamage(f"{path}: truncated event {num} at byte {offset}")
            try:
                channel = body[:clen].decode("ascii")
            except UnicodeDecodeError:
                raise LogDamage(f"{path}: corrupt channel name at byte {offset}") from None
            yield Event(num, utime, channel, body[clen:])
            offset += _HEADER.size + clen + dlen


def encode(events) -> bytes:
    """LCM log bytes of (utime, channel, data) tuples, numbered from 0."""
    out = io.BytesIO()
    for i, (utime, channel, data) in enumerate(events):
        ch = channel.encode("ascii")
        out.write(_HEADER.pack(SYNC, i, utime, len(ch), len(data)))
        out.write(ch)
        out.write(data)
    return out.getvalue()


def write_atomic(path: str, data: bytes) -> None:
    """Write bytes to path through a temp file in the same directory and a rename."""
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp-", suffix=os.path.basename(path))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file the usual mode
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write(path: str, events, level: int = 9) -> None:
    """Write a log atomically; zstd-compressed if path ends with .zst."""
    data = encode(events)
    if path.endswith(".zst"):
        data = zstandard.ZstdCompressor(level=level).compress(data)
    write_atomic(path, data)


if __name__ == "__main__":
    if len(sys.argv) != 2 or sys.argv[1] in ("-h", "--help"):
        print("usage: lcmlog.py [-h] LOG\n\n" + __doc__, file=sys.stdout if "-h" in sys.argv[1:2] or
              "--help" in sys.argv[1:2] else sys.stderr)
        sys.exit(0 if sys.argv[1:2] in (["-h"], ["--help"]) else 2)
    counts: dict[str, int] = {}
    try:
        for ev in read(sys.argv[1]):
            counts[ev.channel] = counts.get(ev.channel, 0) + 1
    except LogDamage as e:
        print(f"warning: {e}", file=sys.stderr)
    except OSError as e:
        sys.exit(f"error: {e}")
    for ch, n in sorted(counts.items()):
        print(f"{ch}\t{n}")
