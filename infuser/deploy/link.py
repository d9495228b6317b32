"""One websocket connection driven in the caller's thread, on websockets' Sans-I/O
layer: the robot-side client's transport. websockets' own synchronous client
reads the socket in a thread of its own and hands each message over, and that
handover is a thread wake-up on every action's path; here a reply is read from
the socket where it is awaited. Plain ws:// only (loopback or a trusted link:
the server asks for a token beyond this machine)."""

from __future__ import annotations

import collections
import socket
import time

from websockets.client import ClientProtocol
from websockets.exceptions import InvalidStatus
from websockets.frames import Frame, Opcode
from websockets.protocol import State
from websockets.uri import parse_uri

__all__ = ["InvalidStatus", "Link", "LinkClosed"]


class LinkClosed(ConnectionError):
    """The connection went: closed by the server, reset, or at end of stream."""


class Link:
    def __init__(
        self,
        url: str,
        *,
        headers: dict[str, str] | None = None,
        timeout: float,
    ):
        uri = parse_uri(url)
        if uri.secure:
            raise ValueError(f"{url}: wss:// is not supported; use ws://.")
        self._timeout = timeout
        self._closed = False
        self._sock = socket.create_connection((uri.host, uri.port), timeout=timeout)
        # Small messages go out at once: Nagle's algorithm would hold an action
        # request behind the samples' unacknowledged bytes.
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._proto = ClientProtocol(uri, max_size=None)
        self._messages: collections.deque[bytes] = collections.deque()
        self._parts: list[bytes] = []
        request = self._proto.connect()
        for key, value in (headers or {}).items():
            request.headers[key] = value
        self._proto.send_request(request)
        try:
            self._write()
            deadline = time.monotonic() + timeout
            while self._proto.state is State.CONNECTING:
                self._read(deadline)
            if self._proto.handshake_exc is not None:
                raise self._proto.handshake_exc
            if self._closed:
                raise LinkClosed("the server closed the connection in the handshake")
        except BaseException:
            self._sock.close()
            raise

    def send(self, data: bytes) -> None:
        if self._closed:
            raise LinkClosed("the server closed the connection")
        self._proto.send_binary(data)
        self._write()
        # Whatever came meanwhile (a refusal, a ping) is taken without waiting,
        # so that pings are answered while only samples are being sent.
        self._read(None)

    def recv(self, timeout: float) -> bytes:
        """The next message; TimeoutError if none comes within `timeout`."""
        deadline = time.monotonic() + timeout
        while not self._messages:
            if self._closed:
                raise LinkClosed("the server closed the connection")
            self._read(deadline)
        return self._messages.popleft()

    def close(self) -> None:
        try:
            if self._proto.state is State.OPEN:
                self._proto.send_close()
                self._write()
        except OSError:
            pass
        finally:
            self._sock.close()

    def _write(self) -> None:
        self._sock.settimeout(self._timeout)  # a server that stops reading
        for data in self._proto.data_to_send():
            if data:
                self._sock.sendall(data)

    def _read(self, deadline: float | None) -> None:
        """Read once: until `deadline` (TimeoutError past it), or only what is
        already there (None)."""
        if deadline is None:
            self._sock.setblocking(False)
        else:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError("no message in time")
            self._sock.settimeout(left)
        try:
            data = self._sock.recv(1 << 16)
        except BlockingIOError:
            return
        except TimeoutError:
            raise TimeoutError("no message in time") from None
        if data:
            self._proto.receive_data(data)
        else:
            self._proto.receive_eof()
        self._write()  # pongs and the closing handshake's replies
        for event in self._proto.events_received():
            if isinstance(event, Frame) and event.opcode in (
                Opcode.BINARY,
                Opcode.TEXT,
                Opcode.CONT,
            ):
                self._parts.append(bytes(event.data))
                if event.fin:
                    self._messages.append(b"".join(self._parts))
                    self._parts.clear()
        if self._proto.handshake_exc is not None:
            raise self._proto.handshake_exc
        # Closed or closing: what came before the close is still read out.
        self._closed = self._proto.state in (State.CLOSING, State.CLOSED) or not data
