"""The live view's WebSocket server, for the clients of both names of Foxglove's protocol.

The Foxglove SDK's server (``foxglove.start_server``) answers only the WebSocket
subprotocol ``foxglove.sdk.v1`` (and ``foxglove.sdk.v1.1``); a client that offers only the
older name of the same protocol, ``foxglove.websocket.v1`` (older Foxglove apps, Lichtblick
before 1.22, the ``@foxglove/ws-protocol`` client library), gets HTTP 400. Foxglove's
stance is that both names mean, today, the same protocol. :class:`LiveServer` therefore
listens on the asked port itself and relays each connection to the SDK's server on a
private loopback port: when a client offers ``foxglove.websocket.v1`` and not the new
name, it asks for ``foxglove.sdk.v1`` in the handshake it relays and answers the client
with the name it offered (the ``Sec-WebSocket-Accept`` digest does not depend on the
subprotocol); everything after the handshake passes through unchanged, byte for byte. A
client that offers neither name gets the SDK's own 400.

Standard library and ``foxglove`` only (``vservo replay --serve`` uses it too).
"""

from __future__ import annotations

import re
import socket
import threading

#: the name the SDK's server answers, and the older name of the same protocol
SDK_SUBPROTOCOL = "foxglove.sdk.v1"
WEBSOCKET_SUBPROTOCOL = "foxglove.websocket.v1"
#: the longest HTTP head accepted from a client [bytes]
MAX_HEAD_BYTES = 64 << 10
#: a client gets this long to send its handshake [s]
HANDSHAKE_TIMEOUT_S = 10.0

_PROTOCOL_HEADER = re.compile(rb"^(sec-websocket-protocol[ \t]*:)([^\r\n]*)(?=\r\n)", re.IGNORECASE | re.MULTILINE)


def rewrite_request(head: bytes) -> tuple[bytes, bool]:
    """(the handshake to relay, whether the answer must be renamed back): a request whose
    ``Sec-WebSocket-Protocol`` offers ``foxglove.websocket.v1`` but no ``foxglove.sdk.*``
    asks for ``foxglove.sdk.v1`` instead; any other request is relayed as it is."""
    m = _PROTOCOL_HEADER.search(head)
    if m is None:
        return head, False
    offered = [p.strip() for p in m.group(2).decode("latin-1").split(",")]
    if WEBSOCKET_SUBPROTOCOL not in offered or any(p.startswith("foxglove.sdk.") for p in offered):
        return head, False
    return head[: m.start(2)] + b" " + SDK_SUBPROTOCOL.encode() + head[m.end(2) :], True


def rewrite_response(head: bytes) -> bytes:
    """The server's answer with ``foxglove.sdk.v1`` named back ``foxglove.websocket.v1``."""
    return _PROTOCOL_HEADER.sub(lambda m: m.group(1) + b" " + WEBSOCKET_SUBPROTOCOL.encode(), head, count=1)


def _read_head(sock: socket.socket) -> tuple[bytes, bytes]:
    """(the HTTP head up to and with its blank line, the bytes read after it)."""
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = sock.recv(4096)
        if not chunk or len(data) > MAX_HEAD_BYTES:
            raise ConnectionError("no complete HTTP head")
        data += chunk
    end = data.index(b"\r\n\r\n") + 4
    return data[:end], data[end:]


def _pump(src: socket.socket, dst: socket.socket) -> None:
    try:
        while chunk := src.recv(1 << 16):
            dst.sendall(chunk)
    except OSError:
        pass
    finally:
        for s in (src, dst):
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass


class LiveServer:
    """A Foxglove WebSocket server on ``context`` at ``ws://host:port`` (port 0: a free one,
    see :attr:`port`) for clients of either subprotocol name (module doc). Raises OSError
    when the port cannot be listened on (in use). :meth:`stop` ends it."""

    def __init__(self, context, *, host: str = "127.0.0.1", port: int = 8765, name: str = "vservo") -> None:
        import foxglove

        self._listener = socket.create_server((host, port), family=socket.AF_INET6 if ":" in host else socket.AF_INET)
        try:
            self._inner = foxglove.start_server(context=context, host="127.0.0.1", port=0, name=name)
        except BaseException:
            self._listener.close()
            raise
        self._inner_port = int(self._inner.port)
        self._stopped = threading.Event()
        self._connections: set[socket.socket] = set()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._accept, name="live-server", daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        return int(self._listener.getsockname()[1])

    def _accept(self) -> None:
        while not self._stopped.is_set():
            try:
                client, _addr = self._listener.accept()
            except OSError:
                return
            threading.Thread(target=self._relay, args=(client,), name="live-server-client", daemon=True).start()

    def _relay(self, client: socket.socket) -> None:
        upstream = None
        try:
            client.settimeout(HANDSHAKE_TIMEOUT_S)
            head, rest = _read_head(client)
            head, rename = rewrite_request(head)
            upstream = socket.create_connection(("127.0.0.1", self._inner_port), timeout=HANDSHAKE_TIMEOUT_S)
            upstream.sendall(head + rest)
            answer, more = _read_head(upstream)
            client.sendall((rewrite_response(answer) if rename else answer) + more)
            client.settimeout(None)
            upstream.settimeout(None)
        except OSError:
            for s in (client, upstream):
                if s is not None:
                    s.close()
            return
        with self._lock:
            self._connections.update((client, upstream))
        back = threading.Thread(target=_pump, args=(upstream, client), name="live-server-down", daemon=True)
        back.start()
        _pump(client, upstream)
        back.join()
        with self._lock:
            self._connections.difference_update((client, upstream))
        client.close()
        upstream.close()

    def stop(self) -> None:
        """Stop listening, close every connection, stop the SDK's server (idempotent)."""
        if self._stopped.is_set():
            return
        self._stopped.set()
        self._listener.close()
        with self._lock:
            for s in self._connections:
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
        self._inner.stop()
