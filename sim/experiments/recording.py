"""A minimal MCAP (https://mcap.dev) writer and reader for recording vservo messages.

MCAP is the standard log container of robotics tools (Foxglove, ROS 2 bags). vservo writes
an *unindexed, unchunked* file, which the format allows and every reader accepts::

    magic  Header  Channel*  Message*  DataEnd  Footer  magic

A channel per key expression, with ``message_encoding`` ``vservo`` (the payload is the
:mod:`hal.runtime.codec` bytes exactly as they travelled on Zenoh) and the schema name and
version in the channel's metadata (schema id 0: the codec is self-describing).
About 100 lines of the specification are needed, so this avoids a dependency.

Record layout: ``u8 opcode, u64 length, content``; strings ``u32 length + UTF-8``;
maps ``u32 byte length + (key, value)*``; times in [ns] since the epoch.
"""

from __future__ import annotations

import struct
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_DATA_END = 0x01, 0x02, 0x03, 0x04, 0x05, 0x0F
MESSAGE_ENCODING = "vservo"


class McapFormatError(ValueError):
    """A file that is not MCAP as this module writes it (``reason`` says where)."""

    def __init__(self, path: str, reason: str) -> None:
        self.path = path
        self.reason = reason
        super().__init__(f"{path}: {reason}")


def _string(s: str) -> bytes:
    raw = s.encode()
    return struct.pack("<I", len(raw)) + raw


def _map(d: dict[str, str]) -> bytes:
    body = b"".join(_string(k) + _string(v) for k, v in sorted(d.items()))
    return struct.pack("<I", len(body)) + body


def _record(opcode: int, content: bytes) -> bytes:
    return struct.pack("<BQ", opcode, len(content)) + content


class McapWriter:
    """Append messages to an MCAP file; thread-safe (Zenoh callbacks call :meth:`write`)."""

    def __init__(self, path: str | Path, profile: str = "", library: str = "vservo") -> None:
        self.path = Path(path)
        self._f: BinaryIO = open(self.path, "wb")
        self._lock = threading.Lock()
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self.count = 0
        self._f.write(MAGIC)
        self._f.write(_record(OP_HEADER, _string(profile) + _string(library)))

    def channel(self, topic: str, metadata: dict[str, str] | None = None) -> int:
        with self._lock:
            return self._channel_locked(topic, metadata or {})

    def _channel_locked(self, topic: str, metadata: dict[str, str]) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            cid = len(self._channels) + 1
            self._channels[topic] = cid
            self._seq[cid] = 0
            content = struct.pack("<HH", cid, 0) + _string(topic) + _string(MESSAGE_ENCODING) + _map(metadata)
            self._f.write(_record(OP_CHANNEL, content))
        return cid

    def write(self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int | None = None, metadata: dict[str, str] | None = None) -> None:
        with self._lock:
            if self._f.closed:
                return
            cid = self._channel_locked(topic, metadata or {})
            self._seq[cid] += 1
            head = struct.pack("<HIQQ", cid, self._seq[cid] & 0xFFFFFFFF, log_time_ns, publish_time_ns if publish_time_ns is not None else log_time_ns)
            self._f.write(_record(OP_MESSAGE, head + bytes(data)))
            self.count += 1

    def close(self) -> None:
        with self._lock:
            if self._f.closed:
                return
            self._f.write(_record(OP_DATA_END, struct.pack("<I", 0)))
            self._f.write(_record(OP_FOOTER, struct.pack("<QQI", 0, 0, 0)))
            self._f.write(MAGIC)
            self._f.close()

    def __enter__(self) -> McapWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass(frozen=True)
class McapMessage:
    topic: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: bytes
    metadata: dict[str, str]


def read_messages(path: str | Path) -> Iterator[McapMessage]:
    """Every message of an MCAP file, in file order (unchunked files only)."""
    path = str(path)
    with open(path, "rb") as f:
        blob = f.read()
    if not blob.startswith(MAGIC) or not blob.endswith(MAGIC):
        raise McapFormatError(path, "missing MCAP magic at the start or the end")
    pos, end = len(MAGIC), len(blob) - len(MAGIC)
    channels: dict[int, tuple[str, dict[str, str]]] = {}

    def string(buf: bytes, at: int) -> tuple[str, int]:
        (n,) = struct.unpack_from("<I", buf, at)
        return buf[at + 4 : at + 4 + n].decode(), at + 4 + n

    while pos < end:
        if pos + 9 > end:
            raise McapFormatError(path, f"truncated record header at byte {pos}")
        opcode, length = struct.unpack_from("<BQ", blob, pos)
        body = blob[pos + 9 : pos + 9 + length]
        if len(body) != length:
            raise McapFormatError(path, f"truncated record at byte {pos}")
        pos += 9 + length
        if opcode == OP_CHANNEL:
            cid, _schema = struct.unpack_from("<HH", body, 0)
            topic, at = string(body, 4)
            _enc, at = string(body, at)
            (mlen,) = struct.unpack_from("<I", body, at)
            at += 4
            stop = at + mlen
            meta: dict[str, str] = {}
            while at < stop:
                k, at = string(body, at)
                v, at = string(body, at)
                meta[k] = v
            channels[cid] = (topic, meta)
        elif opcode == OP_MESSAGE:
            cid, seq, log_time, pub_time = struct.unpack_from("<HIQQ", body, 0)
            if cid not in channels:
                raise McapFormatError(path, f"message on undeclared channel {cid}")
            topic, meta = channels[cid]
            yield McapMessage(topic, log_time, pub_time, seq, bytes(body[22:]), meta)
        elif opcode == OP_FOOTER:
            break
