"""``vservo can-bus``: one virtual CAN bus shared by processes (and machines), without vcan.

python-can's ``virtual`` interface only reaches its own process, and a SocketCAN ``vcan``
bus needs a kernel module that is not everywhere.  This serves one bus over WebSocket with
`python-can-remote <https://github.com/christiansandberg/python-can-remote>`_'s server:
every client is an ordinary python-can bus of python-can-remote's ``remote`` interface,

    can.Bus(interface="remote", channel="ws://127.0.0.1:54701/")

so the CAN driver, ``canopen``, ``vservo emulate-arm`` and ``vservo can-monitor`` work on it
unchanged (``--can-interface remote --can-channel ws://127.0.0.1:54701/``).  A frame sent by one
client reaches every other client (not itself, like a CAN controller without loop-back),
with its flags (extended id, remote, error, FD) and data as sent, stamped at reception.

Two servers speak that protocol: :class:`VirtualCanBus` (the default), a one-thread relay
written here, and :class:`PythonCanRemoteBus`, python-can-remote's own (``--server
python-can-remote``; two threads and a python-can ``virtual`` bus per client: on a loaded
2-core machine a burst of 7 frames took ~2.5 ms through it, too slow for a CiA 402 cycle;
``vservo bench can`` measures both).  The latter also shares a real bus.

The bus is a message switch, not a wire: no arbitration, no bit timing, no ACK (a frame
sent with nobody listening is not an error), and a frame takes a few hundred µs from one
process to another (``vservo bench can`` measures it) instead of ~0.1 ms on a real
1 Mbit/s bus.

    vservo can-bus                       # ws://127.0.0.1:54701/, until Ctrl-C
    vservo can-bus --port 0              # a free port, printed on the first line
    vservo can-bus --host 0.0.0.0 --can-interface socketcan --can-channel can0   # share a real bus
"""

from __future__ import annotations

import argparse
import errno
import json
import logging
import os
import selectors
import socket
import struct
import sys
import threading
import time

log = logging.getLogger(__name__)

#: python-can-remote's default port
DEFAULT_PORT = 54701
DEFAULT_HOST = "127.0.0.1"


class VirtualBusError(OSError):
    """The shared bus could not be served on ``host``:``port``: ``reason`` says why."""

    def __init__(self, host: str, port: int, reason: str) -> None:
        self.host = host
        self.port = port
        self.reason = reason
        super().__init__(f"cannot serve the CAN bus on {host}:{port}: {reason}")


def bus_url(host: str, port: int) -> str:
    """The client channel of a server on ``host``:``port`` (``ws://host:port/``)."""
    return f"ws://{host}:{port}/"


#: python-can-remote's binary frame: type 1, >d timestamp, >I id, >B dlc, >B flags, data
_BINARY_HEAD = struct.Struct(">BdIBB")
_TEXT, _BINARY, _CLOSE, _PING, _PONG = 0x1, 0x2, 0x8, 0x9, 0xA
#: a client whose unsent output exceeds this [bytes] is too slow to be on the bus: dropped
MAX_BACKLOG = 1 << 20


def _ws_frame(opcode: int, payload: bytes) -> bytes:
    """An unmasked (server -> client) WebSocket frame."""
    n = len(payload)
    if n <= 125:
        head = bytes((0x80 | opcode, n))
    elif n <= 0xFFFF:
        head = bytes((0x80 | opcode, 126)) + struct.pack(">H", n)
    else:
        head = bytes((0x80 | opcode, 127)) + struct.pack(">Q", n)
    return head + payload


class _Client:
    def __init__(self, sock: socket.socket, address) -> None:
        self.sock = sock
        self.address = address
        self.inbuf = bytearray()
        self.outbuf = bytearray()
        self.upgraded = False  # WebSocket handshake done
        self.joined = False  # bus_request answered: frames flow
        self.closed = False
        self.periodic: dict[int, list] = {}  # arbitration id -> [payload, period, next, end]


class VirtualCanBus:
    """A virtual CAN bus for python-can's ``remote`` interface: a frame sent by one client
    reaches every other client (not itself), relayed by one thread.

    It speaks python-can-remote's protocol (WebSocket, ``can.binary+json.v1``: the
    ``bus_request`` / ``bus_response`` handshake, binary frames, ``periodic_start`` /
    ``periodic_stop``), so clients are ``can.Bus(interface="remote", channel=url)``
    unchanged.  Unlike python-can-remote's own server (:class:`PythonCanRemoteBus`, two
    threads and a python-can ``virtual`` bus per client), a frame is relayed as bytes by a
    single ``selectors`` loop: no thread hand-off, no message object, no copy per client,
    which is what makes a CiA 402 cycle (7 frames out, 7 back) fit a few milliseconds.

    ``host``/``port``: where to listen (port 0: a free one, see :attr:`port`).
    :meth:`start` serves from a thread, :meth:`serve_forever` from the caller's;
    :meth:`close` disconnects every client.  ``frames`` counts the frames relayed.
    """

    kind = "vservo relay"

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT) -> None:
        self._listener = _listen(host, port)
        self.host = host
        self.port = int(self._listener.getsockname()[1])
        self._selector = selectors.DefaultSelector()
        self._selector.register(self._listener, selectors.EVENT_READ, None)
        self._clients: list[_Client] = []
        self._wake_r, self._wake_w = socket.socketpair()
        self._selector.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.frames = 0

    @property
    def url(self) -> str:
        """The channel clients pass with ``interface="remote"``."""
        return bus_url(self.host, self.port)

    @property
    def clients(self) -> int:
        """Clients on the bus now."""
        return sum(1 for c in self._clients if c.joined and not c.closed)

    def start(self) -> VirtualCanBus:
        self._thread = threading.Thread(target=self.serve_forever, name="vservo-can-bus", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop serving and close every client's connection (idempotent)."""
        self._stop.set()
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._thread is None:
            self._teardown()

    def __enter__(self) -> VirtualCanBus:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ the loop
    def serve_forever(self) -> None:
        try:
            while not self._stop.is_set():
                timeout = self._next_periodic_delay()
                for key, _events in self._selector.select(timeout):
                    if key.data is None:
                        self._accept()
                    elif key.data == "wake":
                        self._wake_r.recv(64)
                    else:
                        self._read(key.data)
                self._run_periodic()
                self._flush()
        finally:
            if self._thread is None or self._thread is threading.current_thread():
                self._teardown()

    def _teardown(self) -> None:
        for client in list(self._clients):
            if not client.closed:
                try:
                    client.sock.setblocking(True)
                    client.sock.settimeout(0.2)
                    client.sock.sendall(bytes(client.outbuf) + _ws_frame(_CLOSE, struct.pack(">H", 1001) + b"server closing"))
                except OSError:
                    pass
            self._drop(client)
        for sock in (self._listener, self._wake_r, self._wake_w):
            try:
                self._selector.unregister(sock)
            except (KeyError, ValueError, OSError):
                pass
            sock.close()

    def _accept(self) -> None:
        try:
            sock, address = self._listener.accept()
        except OSError:
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        client = _Client(sock, address)
        self._clients.append(client)
        self._selector.register(sock, selectors.EVENT_READ, client)

    def _drop(self, client: _Client) -> None:
        if client in self._clients:
            self._clients.remove(client)
        if not client.closed:
            client.closed = True
            try:
                self._selector.unregister(client.sock)
            except (KeyError, ValueError, OSError):
                pass
            client.sock.close()
            if client.joined:
                log.info("client %s left the bus", client.address)

    def _read(self, client: _Client) -> None:
        try:
            data = client.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self._drop(client)
            return
        client.inbuf += data
        if not client.upgraded:
            self._handshake(client)
        while client.upgraded and not client.closed and self._one_message(client):
            pass

    def _handshake(self, client: _Client) -> None:
        end = client.inbuf.find(b"\r\n\r\n")
        if end < 0:
            if len(client.inbuf) > 16384:
                self._drop(client)
            return
        head = bytes(client.inbuf[:end]).decode("latin-1").split("\r\n")
        del client.inbuf[: end + 4]
        headers = {}
        for line in head[1:]:
            name, _, value = line.partition(":")
            headers[name.strip().lower()] = value.strip()
        protocols = [p.strip() for p in headers.get("sec-websocket-protocol", "").split(",")]
        if headers.get("upgrade", "").lower() != "websocket" or "sec-websocket-key" not in headers:
            body = b"vservo can-bus: a CAN bus for python-can's remote interface: can.Bus(interface='remote', channel='ws://...')\n"
            client.outbuf += (b"HTTP/1.1 400 Bad Request\r\nContent-Type: text/plain\r\nConnection: close\r\n"
                              b"Content-Length: " + str(len(body)).encode() + b"\r\n\r\n" + body)
            self._flush_one(client)
            self._drop(client)
            return
        if "can.binary+json.v1" not in protocols:
            client.outbuf += b"HTTP/1.1 400 Bad Request\r\nConnection: close\r\nContent-Length: 0\r\n\r\n"
            self._flush_one(client)
            self._drop(client)
            log.warning("client %s refused: it does not speak can.binary+json.v1", client.address)
            return
        from can_remote.websocket import get_accept_key

        client.outbuf += (
            "HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Accept: {get_accept_key(headers['sec-websocket-key'])}\r\n"
            "Sec-WebSocket-Protocol: can.binary+json.v1\r\n\r\n"
        ).encode()
        client.upgraded = True

    def _one_message(self, client: _Client) -> bool:
        """Take one complete WebSocket frame out of ``client.inbuf`` (False: none yet)."""
        buf = client.inbuf
        if len(buf) < 2:
            return False
        opcode, n, pos = buf[0] & 0x0F, buf[1] & 0x7F, 2
        masked = buf[1] & 0x80
        if n == 126:
            if len(buf) < 4:
                return False
            n, pos = struct.unpack_from(">H", buf, 2)[0], 4
        elif n == 127:
            if len(buf) < 10:
                return False
            n, pos = struct.unpack_from(">Q", buf, 2)[0], 10
        if masked:
            if len(buf) < pos + 4:
                return False
            mask, pos = bytes(buf[pos : pos + 4]), pos + 4
        if len(buf) < pos + n:
            return False
        payload = bytes(buf[pos : pos + n])
        del buf[: pos + n]
        if masked and n:
            key = int.from_bytes((mask * (n // 4 + 1))[:n], "big")
            payload = (int.from_bytes(payload, "big") ^ key).to_bytes(n, "big")
        if opcode == _BINARY:
            self._relay(client, payload)
        elif opcode == _TEXT:
            self._event(client, payload)
        elif opcode == _PING:
            client.outbuf += _ws_frame(_PONG, payload)
        elif opcode == _CLOSE:
            client.outbuf += _ws_frame(_CLOSE, payload[:2])
            self._flush_one(client)
            self._drop(client)
            return False
        return True

    def _relay(self, sender: _Client, payload: bytes) -> None:
        if not sender.joined or len(payload) < _BINARY_HEAD.size or payload[0] != 1:
            return
        # stamped at reception, like a CAN controller (python-can's virtual bus does too)
        frame = _ws_frame(_BINARY, payload[:1] + struct.pack(">d", time.time()) + payload[9:])
        self.frames += 1
        for client in self._clients:
            if client is not sender and client.joined and not client.closed:
                client.outbuf += frame

    def _event(self, client: _Client, payload: bytes) -> None:
        try:
            event = json.loads(payload.decode("utf-8"))
            kind = event["type"]
        except (ValueError, KeyError, TypeError):
            return
        if kind == "bus_request" and not client.joined:
            client.joined = True
            info = json.dumps({"type": "bus_response", "payload": {"channel_info": "vservo can-bus (virtual)"}})
            client.outbuf += _ws_frame(_TEXT, info.encode())
            log.info("client %s joined the bus", client.address)
        elif kind == "message" and client.joined:  # a JSON frame: relay it as binary
            m = event.get("payload", {})
            flags = (1 if m.get("is_extended_id") else 0) | (2 if m.get("is_remote_frame") else 0) | (
                4 if m.get("is_error_frame") else 0) | (8 if m.get("is_fd") else 0)
            data = bytes(m.get("data", []))
            self._relay(client, _BINARY_HEAD.pack(1, 0.0, int(m.get("arbitration_id", 0)), len(data), flags) + data)
        elif kind == "periodic_start" and client.joined:
            p = event["payload"]
            m = p["msg"]
            flags = (1 if m.get("is_extended_id") else 0) | (2 if m.get("is_remote_frame") else 0) | (8 if m.get("is_fd") else 0)
            data = bytes(m.get("data", []))
            frame = _BINARY_HEAD.pack(1, 0.0, int(m["arbitration_id"]), len(data), flags) + data
            now = time.monotonic()
            end = now + float(p["duration"]) if p.get("duration") else None
            client.periodic[int(m["arbitration_id"])] = [frame, float(p["period"]), now, end]
        elif kind == "periodic_stop":
            client.periodic.pop(int(event.get("payload", -1)), None)

    def _next_periodic_delay(self) -> float:
        due = [task[2] for c in self._clients for task in c.periodic.values()]
        return max(0.0, min(due) - time.monotonic()) if due else 0.5

    def _run_periodic(self) -> None:
        now = time.monotonic()
        for client in list(self._clients):
            for arb_id, task in list(client.periodic.items()):
                frame, period, due, end = task
                if end is not None and now >= end:
                    del client.periodic[arb_id]
                elif now >= due:
                    self._relay(client, frame)
                    task[2] = due + period if due + period > now else now + period

    def _flush(self) -> None:
        for client in list(self._clients):
            if client.outbuf:
                self._flush_one(client)

    def _flush_one(self, client: _Client) -> None:
        if client.closed:
            return
        try:
            sent = client.sock.send(client.outbuf)
        except (BlockingIOError, InterruptedError):
            sent = 0
        except OSError:
            self._drop(client)
            return
        del client.outbuf[:sent]
        if len(client.outbuf) > MAX_BACKLOG:
            log.warning("client %s dropped: %d bytes not read", client.address, len(client.outbuf))
            self._drop(client)


def _listen(host: str, port: int) -> socket.socket:
    try:
        sock = socket.create_server((host, int(port)), reuse_port=False)
    except OverflowError as exc:
        raise VirtualBusError(host, int(port), "a TCP port is 0..65535") from exc
    except socket.gaierror as exc:
        raise VirtualBusError(host, int(port), f"unknown host ({exc.strerror})") from exc
    except OSError as exc:
        if exc.errno == errno.EADDRINUSE:
            reason = "the port is in use (another vservo can-bus?): choose --port N, or --port 0 for a free one"
        elif exc.errno == errno.EADDRNOTAVAIL:
            reason = f"{host} is not an address of this machine"
        else:
            reason = exc.strerror or str(exc)
        raise VirtualBusError(host, int(port), reason) from exc
    sock.setblocking(False)
    return sock


class PythonCanRemoteBus:
    """python-can-remote's own server (``python -m can_remote``) sharing the bus
    ``interface``/``channel``/``bitrate`` (default a private ``virtual`` channel): each
    client gets two threads and its own python-can bus in the server.  It is what shares a
    real bus (``--can-interface socketcan --can-channel can0``) with other machines; for a virtual
    bus :class:`VirtualCanBus` relays the same protocol faster.  Same methods."""

    kind = "python-can-remote server"

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *, interface: str = "virtual",
                 channel: str | None = None, bitrate: int | None = None) -> None:
        from can_remote.server import RemoteServer

        config: dict = {"interface": interface}
        if interface == "virtual":
            config["channel"] = channel or f"vservo-can-bus-{os.getpid()}-{id(self):x}"
        elif channel is not None:
            config["channel"] = channel
        if bitrate is not None:
            config["bitrate"] = int(bitrate)
        self.config = config
        _listen(host, port).close()  # the same one-line errors as VirtualCanBus
        self._server = RemoteServer(host, int(port), **config)
        self._server.block_on_close = False  # a client that never reads must not block close()
        self.host = host
        self.port = int(self._server.server_port)
        self._thread: threading.Thread | None = None

    url = VirtualCanBus.url

    @property
    def clients(self) -> int:
        return len(self._server.clients)

    def start(self) -> PythonCanRemoteBus:
        self._thread = threading.Thread(target=self.serve_forever, name="vservo-can-bus", daemon=True)
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        self._server.serve_forever(poll_interval=0.1)

    def close(self) -> None:
        if self._thread is not None:
            self._server.shutdown()
            self._thread.join(timeout=2.0)
            self._thread = None
        for client in list(self._server.clients):
            client.running = False
            try:
                client.terminate(ConnectionAbortedError("the vservo can-bus server closed"))
            except OSError:
                pass
        self._server.server_close()

    def __enter__(self) -> PythonCanRemoteBus:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()


# ------------------------------------------------------------------ the command
def add_arguments(parser: argparse.ArgumentParser) -> None:
    from hal.runtime.cli_args import host_name

    parser.add_argument("--host", type=host_name, default=DEFAULT_HOST,
                        help=f"address to listen on (default {DEFAULT_HOST}: this machine only; 0.0.0.0: every network)")
    from hal.runtime import cli_args

    parser.add_argument("--port", type=cli_args.port_number, default=DEFAULT_PORT,
                        help=f"TCP port (default {DEFAULT_PORT}; 0: a free port, printed on the first line)")
    cli_args.add_can_bus_arguments(
        parser,
        interface=("virtual", "the bus shared: python-can interface (default virtual: a bus that exists only in this server)"),
        channel=(None, "its channel (e.g. can0 to share a real bus with other machines)"),
        bitrate_help="its bit rate [bit/s], where the interface sets one",
    )
    parser.add_argument("--server", choices=("vservo", "python-can-remote"), default=None,
                        help="vservo: the one-thread relay (default for the virtual bus); python-can-remote: its own "
                        "server (always, to share a real bus)")
    from hal.can.clock import PRIORITY_POLICIES

    parser.add_argument("--priority", choices=PRIORITY_POLICIES, default="auto",
                        help="scheduling priority of the server, which stands in for the wire: fifo (SCHED_FIFO 10: "
                             "before every ordinary thread, CPU burners included), nice (niceness -5), auto (fifo, else "
                             "nice, else unchanged: both need root or CAP_SYS_NICE; default), none")
    parser.add_argument("--verbose", "-v", action="store_true", help="log every client connection")


def make_server(host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *, interface: str = "virtual",
                channel: str | None = None, bitrate: int | None = None, server: str | None = None):
    """The server of a shared bus: :class:`VirtualCanBus` for a virtual bus (unless
    ``server="python-can-remote"``), :class:`PythonCanRemoteBus` to share a real one."""
    if server not in (None, "vservo", "python-can-remote"):
        raise ValueError(f"server must be vservo or python-can-remote, got {server!r}")
    if interface != "virtual" and server == "vservo":
        raise ValueError("the vservo relay only serves a virtual bus; a real one is shared by python-can-remote's server")
    if interface == "virtual" and server != "python-can-remote":
        return VirtualCanBus(host, port)
    return PythonCanRemoteBus(host, port, interface=interface, channel=channel, bitrate=bitrate)


def run(args: argparse.Namespace) -> int:
    from hal.can.logs import configure_can_logging, sigterm_as_interrupt

    configure_can_logging(args.verbose)
    logging.getLogger("can_remote").setLevel(logging.INFO if args.verbose else logging.WARNING)
    if args.can_interface != "virtual":
        from hal.can.bus import CanBusError, open_bus

        try:  # check the shared bus opens, for a one-line error instead of one per client
            open_bus(args.can_interface, args.can_channel, args.can_bitrate).shutdown()
        except CanBusError as exc:
            print(f"vservo can-bus: {exc}", file=sys.stderr)
            return 1
    try:
        server = make_server(args.host, args.port, interface=args.can_interface, channel=args.can_channel,
                             bitrate=args.can_bitrate, server=args.server)
    except (VirtualBusError, ValueError) as exc:
        print(f"vservo can-bus: {exc}", file=sys.stderr)
        return 1
    from hal.can.clock import raise_thread_priority

    sigterm_as_interrupt()
    priority = raise_thread_priority(args.priority)  # the serving thread (and python-can-remote's, started from it)
    shared = "a virtual bus" if args.can_interface == "virtual" else f"{args.can_interface} {args.can_channel or ''}".strip()
    shared += f", {server.kind}, priority {priority}"
    print(f"# vservo can-bus: {server.url} ({shared}); clients: --can-interface remote --can-channel {server.url}; Ctrl-C to stop",
          flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.close()
    return 0
