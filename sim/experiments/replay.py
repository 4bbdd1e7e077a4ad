"""``vservo replay RUN_DIR``: read a recording back (``RUN_DIR/messages.mcap``, or any MCAP file).

Reads with the official MCAP reader (``mcap``) and decodes with ``mcap-protobuf-support``
(Foxglove's protobuf schemas travel in the file) or as JSON: nothing of vservo is needed
to read a recording, and the reading functions import nothing of vservo (the command line
uses vservo's argument checks, :mod:`hal.runtime.cli_args`).

- ``vservo replay RUN_DIR``: the channels (topic, schema, encoding, messages, rate), the
  duration and the metadata;
- ``--check``: decode every message; exit 1 if a channel has no schema or a message does
  not decode (and say which);
- ``--topic /controller/events --limit 20``: print decoded messages as JSON lines (bytes
  fields, e.g. the JPEG images, as their size);
- ``--serve``: play the recording on a Foxglove WebSocket (``ws://127.0.0.1:8765``, at
  ``--speed`` times real time), as the live view would have shown it.
"""

from __future__ import annotations

import argparse
import base64
import json
import signal
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

#: what the reader needs; both are pip packages (``pip install mcap mcap-protobuf-support``)
READER_PACKAGES = ("mcap", "mcap-protobuf-support")


class ReplayError(Exception):
    """A recording that cannot be read: ``path`` and ``reason``."""

    def __init__(self, path: str, reason: str) -> None:
        self.path = path
        self.reason = reason
        super().__init__(f"{path}: {reason}")


#: the bytes an MCAP file starts and ends with
MCAP_MAGIC = b"\x89MCAP0\r\n"


def recording_path(path: str | Path) -> Path:
    """``path`` itself if it is a file, ``path/messages.mcap`` if it is a run directory;
    :class:`ReplayError` when it is not a finished MCAP file: missing, not a regular file
    (a FIFO would block the read), not MCAP at all, or unfinished (a recording still being
    written, or cut short: no footer, hence no summary)."""
    import os
    import stat

    p = Path(path)
    if p.is_dir():
        p = p / "messages.mcap"
        if not p.exists():
            raise ReplayError(str(p), "no such recording: the folder has no messages.mcap (give a run directory or an .mcap file)")
    try:
        mode = os.stat(p).st_mode
    except OSError as exc:
        raise ReplayError(str(p), f"no such recording ({exc.strerror}; give a run directory or an .mcap file)") from None
    if not stat.S_ISREG(mode):
        raise ReplayError(str(p), "not a regular file (a FIFO or a device): give a run directory or an .mcap file")
    size = p.stat().st_size
    with open(p, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
        f.seek(max(0, size - len(MCAP_MAGIC)))
        tail = f.read()
    if head != MCAP_MAGIC:
        raise ReplayError(str(p), "not an MCAP file (it does not start with the MCAP magic bytes)")
    if tail != MCAP_MAGIC or size < 2 * len(MCAP_MAGIC):
        raise ReplayError(str(p), f"an unfinished recording ({size} bytes, no footer): still being written, or its writer "
                                  "stopped before closing it; read it once the recording has ended")  # fmt: skip
    return p


def _reader(f):
    try:
        from mcap.reader import make_reader
    except ImportError as exc:
        raise ReplayError(getattr(f, "name", "?"), f"the MCAP reader is missing ({exc.name}): pip install {' '.join(READER_PACKAGES)}") from None
    return make_reader(f)


class Decoders:
    """Channel -> a decoder of its messages to plain dicts: protobuf through the schema in
    the file (``mcap-protobuf-support``'s factory), JSON parsed; bytes fields of images shown
    as their size (``<N bytes>``) unless ``keep_bytes``."""

    def __init__(self, *, keep_bytes: bool = False) -> None:
        try:
            from google.protobuf.json_format import MessageToDict
            from mcap_protobuf.decoder import DecoderFactory
        except ImportError as exc:
            raise ReplayError("-", f"the protobuf decoder is missing ({exc.name}): pip install {' '.join(READER_PACKAGES)}") from None
        self._factory = DecoderFactory()
        self._to_dict = MessageToDict
        self.keep_bytes = keep_bytes
        self._cache: dict[int, object] = {}

    def decode(self, schema, channel, message) -> dict:
        """The message as a dict; raises :class:`ReplayError` for an encoding or schema
        without a decoder, and the decoder's own error for bytes that do not decode."""
        fn = self._cache.get(channel.id)
        if fn is None:
            fn = self._cache[channel.id] = self._decoder(schema, channel)
        return fn(message.data)

    def _decoder(self, schema, channel):
        if channel.message_encoding == "json":
            return json.loads
        if channel.message_encoding != "protobuf":
            raise ReplayError(channel.topic, f"message encoding {channel.message_encoding!r}: neither protobuf nor json")
        proto = self._factory.decoder_for("protobuf", schema)
        if proto is None:
            raise ReplayError(channel.topic, f"no protobuf decoder for schema {schema.name if schema else None!r}")
        is_image = schema.name in ("foxglove.CompressedImage", "foxglove.RawImage")

        def decode(data: bytes) -> dict:
            d = self._to_dict(proto(data), preserving_proto_field_name=True)
            if is_image and not self.keep_bytes and isinstance(d.get("data"), str):
                d["data"] = f"<{len(base64.b64decode(d['data']))} bytes>"
            return d

        return decode


def summarise(path: str | Path) -> dict:
    """The recording's summary section: ``messages``, ``chunks``, ``duration_s``, ``bytes``,
    ``channels`` (topic -> {schema, schema_encoding, message_encoding, messages, rate_hz}),
    ``metadata`` (name -> dict) and ``attachments`` (names). Raises :class:`ReplayError`
    when the file has no summary (an unfinished recording)."""
    from mcap.exceptions import McapError

    p = recording_path(path)
    with open(p, "rb") as f:
        reader = _reader(f)
        try:
            summary = reader.get_summary()
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            attachments = [a.name for a in reader.iter_attachments()]
        except (McapError, EOFError, ValueError) as exc:
            raise ReplayError(str(p), f"not a complete MCAP file: {type(exc).__name__}: {exc}") from None
    if summary is None or summary.statistics is None:
        raise ReplayError(str(p), "no summary section with statistics (unfinished recording?)")
    st = summary.statistics
    duration = (st.message_end_time - st.message_start_time) / 1e9 if st.message_count else 0.0
    channels = {}
    for cid, ch in sorted(summary.channels.items()):
        schema = summary.schemas.get(ch.schema_id)
        n = int(st.channel_message_counts.get(cid, 0))
        channels[ch.topic] = {
            "schema": schema.name if schema else "", "schema_encoding": schema.encoding if schema else "",
            "message_encoding": ch.message_encoding, "messages": n, "rate_hz": round(n / duration, 2) if duration > 0 else 0.0,
        }  # fmt: skip
    return {
        "path": str(p), "bytes": p.stat().st_size, "messages": int(st.message_count), "chunks": int(st.chunk_count),
        "duration_s": round(duration, 3), "start_ns": int(st.message_start_time), "channels": channels,
        "metadata": metadata, "attachments": attachments,
    }  # fmt: skip


def decoded_messages(path: str | Path, topics: Sequence[str] | None = None) -> Iterator[tuple[str, int, dict]]:
    """(topic, log time [ns since the epoch], message as a dict) of every message (of
    ``topics``), in log-time order (:class:`Decoders`)."""
    p = recording_path(path)
    decoders = Decoders()
    with open(p, "rb") as f:
        reader = _reader(f)
        for schema, channel, message in reader.iter_messages(topics=list(topics) if topics else None, log_time_order=True):
            yield channel.topic, message.log_time, decoders.decode(schema, channel, message)


def check(path: str | Path) -> tuple[dict, list[str]]:
    """(summary, problems): every channel needs a schema (protobuf or JSON schema) and every
    message must decode with it; ``problems`` says what does not, one line each."""
    info = summarise(path)
    problems = [f"{t}: no schema" for t, c in info["channels"].items() if not c["schema"] or c["schema_encoding"] not in ("protobuf", "jsonschema")]
    seen = 0
    decoders = Decoders()
    with open(recording_path(path), "rb") as f:
        reader = _reader(f)
        for schema, channel, message in reader.iter_messages():
            seen += 1
            try:
                decoders.decode(schema, channel, message)
            except Exception as exc:  # noqa: BLE001 - every failure is a finding
                problems.append(f"{channel.topic}: message at {message.log_time} does not decode: {type(exc).__name__}: {exc}")
                if len(problems) > 20:
                    problems.append("... (stopped after 20 problems)")
                    break
    if seen != info["messages"]:
        problems.append(f"the summary counts {info['messages']} messages, the data section holds {seen}")
    return info, problems


def serve(path: str | Path, *, port: int = 8765, host: str = "127.0.0.1", speed: float = 1.0, loop: bool = False, on_start=None, should_stop=None) -> int:
    """Play the recording on a Foxglove WebSocket at ``speed`` times real time (each message
    with its recorded log time); returns the number of messages sent. ``on_start(server)``
    is called once the server listens; ``should_stop()`` ends the playback early."""
    import foxglove

    if not speed > 0:
        raise ReplayError(str(path), f"speed must be > 0, got {speed}")
    info = summarise(path)
    ctx = foxglove.Context()
    from sim.experiments.live_server import LiveServer  # both names of Foxglove's subprotocol, like the live view

    server = LiveServer(ctx, host=host, port=port, name=f"vservo replay {Path(info['path']).parent.name}")
    sent = 0
    try:
        channels = {}
        with open(info["path"], "rb") as f:
            reader = _reader(f)
            summary = reader.get_summary()
            for ch in summary.channels.values():
                sc = summary.schemas.get(ch.schema_id)
                schema = foxglove.Schema(name=sc.name, encoding=sc.encoding, data=bytes(sc.data)) if sc else None
                channels[ch.id] = foxglove.Channel(ch.topic, schema=schema, message_encoding=ch.message_encoding, context=ctx, metadata=dict(ch.metadata))
        if on_start is not None:
            on_start(server)
        while True:
            with open(info["path"], "rb") as f:
                reader = _reader(f)
                wall0 = log0 = None
                for _schema, channel, message in reader.iter_messages(log_time_order=True):
                    if should_stop is not None and should_stop():
                        return sent
                    if wall0 is None:
                        wall0, log0 = time.monotonic(), message.log_time
                    delay = (message.log_time - log0) / 1e9 / speed - (time.monotonic() - wall0)
                    if delay > 0:
                        time.sleep(delay)
                    channels[channel.id].log(bytes(message.data), log_time=message.log_time)
                    sent += 1
            if not loop:
                return sent
    finally:
        server.stop()


def _table(info: dict) -> str:
    rows = [("topic", "schema", "encoding", "messages", "rate [Hz]")]
    for topic, c in info["channels"].items():
        rows.append((topic, c["schema"] or "(none)", c["message_encoding"], str(c["messages"]), f"{c['rate_hz']:g}"))
    widths = [max(len(r[i]) for r in rows) for i in range(5)]
    lines = ["  ".join(cell.ljust(w) if i < 3 else cell.rjust(w) for i, (cell, w) in enumerate(zip(r, widths))) for r in rows]
    head = (f"{info['path']}: {info['bytes'] / 1e6:.2f} MB, {info['messages']} messages on {len(info['channels'])} channels, "
            f"{info['duration_s']:.1f} s, {info['chunks']} chunk(s)")  # fmt: skip
    meta = [f"metadata {name}: {json.dumps(values)}" for name, values in info["metadata"].items()]
    if info["attachments"]:
        meta.append(f"attachments: {', '.join(info['attachments'])}")
    return "\n".join([head, *lines, *meta])


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from hal.runtime import cli_args

    parser.add_argument("path", type=Path, help="a run directory (its messages.mcap) or an MCAP file")
    parser.add_argument("--json", action="store_true", help="print the summary (or --check's findings) as JSON")
    parser.add_argument("--check", action="store_true", help="decode every message; exit 1 if one does not or a channel has no schema")
    parser.add_argument("--topic", action="append", default=[], help="print the decoded messages of this topic as JSON lines (repeatable)")
    parser.add_argument("--limit", type=cli_args.nonnegative_int, default=0, help="with --topic: at most this many messages (default 0: all)")
    parser.add_argument("--serve", action="store_true", help="play the recording on a Foxglove WebSocket")
    parser.add_argument("--port", type=cli_args.port_number, default=8765, help="--serve: the WebSocket's port on 127.0.0.1 (default 8765; 0: a free one)")
    parser.add_argument("--speed", type=cli_args.positive_float, default=1.0, help="--serve: times real time (default 1)")
    parser.add_argument("--loop", action="store_true", help="--serve: start again at the end")


def run(args: argparse.Namespace) -> int:
    """0 read (and, with ``--check``, every message decodes), 1 a problem found or a path
    that is not a finished recording, 2 a usage mistake (argparse)."""
    from hal.runtime.cli_args import check_port_free, guarded

    def body() -> int:
        try:
            return _run(args, check_port_free)
        except ReplayError as exc:
            print(f"vservo replay: {exc}", file=sys.stderr)
            return 1

    return guarded("replay", body)


def _run(args: argparse.Namespace, check_port_free) -> int:
    if args.topic:
        for n, (topic, t_ns, msg) in enumerate(decoded_messages(args.path, args.topic)):
            if args.limit and n >= args.limit:
                break
            print(json.dumps({"topic": topic, "log_time_ns": t_ns, "message": msg}, ensure_ascii=False))
        return 0
    if args.serve:
        recording_path(args.path)
        check_port_free(args.port, "--port")
        stop = threading.Event()  # SIGINT / SIGTERM end the playback
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
        sent = serve(args.path, port=args.port, speed=args.speed, loop=args.loop, should_stop=stop.is_set,
                     on_start=lambda s: print(f"playing {recording_path(args.path)} on ws://127.0.0.1:{s.port} (Foxglove: Open connection → Foxglove WebSocket)", flush=True))  # fmt: skip
        print(f"{sent} message(s) played")
        return 0
    if args.check:
        info, problems = check(args.path)
        if args.json:
            print(json.dumps({"summary": info, "problems": problems}, indent=2))
        else:
            print(_table(info))
            print("\n".join(problems) if problems else f"check: every one of the {info['messages']} messages decodes with its channel's schema")
        return 1 if problems else 0
    info = summarise(args.path)
    print(json.dumps(info, indent=2) if args.json else _table(info))
    return 0
