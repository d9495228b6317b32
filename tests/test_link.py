"""The client's transport against websockets' own asyncio server on 127.0.0.1: a
message sent in fragments comes back whole, a ping sent while the client only
sends is answered, and a server that closes is told apart from a slow one."""

from __future__ import annotations

import asyncio
import threading

import pytest
from websockets.asyncio.server import serve

from infuser.deploy.link import InvalidStatus, Link, LinkClosed


def _server(handler, **kw):
    """A websockets server in a thread; returns its port and a stop function."""
    box: list = []
    stop = threading.Event()

    async def main() -> None:
        async with serve(handler, "127.0.0.1", 0, compression=None, **kw) as s:
            box.append(s.sockets[0].getsockname()[1])
            while not stop.is_set():
                await asyncio.sleep(0.01)

    thread = threading.Thread(target=asyncio.run, args=(main(),), daemon=True)
    thread.start()
    while not box:
        thread.join(0.01)

    def close() -> None:
        stop.set()
        thread.join(5)

    return box[0], close


def test_fragments_are_joined_and_pings_answered_while_only_sending():
    pongs: list[float] = []

    async def handler(ws):
        await ws.send([b"ab", b"cd", b"ef"])  # one message, three frames
        got = await ws.recv()
        pong = await ws.ping()
        await ws.send(b"pinged")
        # The client only sends from here on; its sends read the ping.
        pongs.append(await asyncio.wait_for(pong, 5))
        await ws.send(got[::-1])

    port, close = _server(handler)
    try:
        link = Link(f"ws://127.0.0.1:{port}", timeout=5)
        assert link.recv(5) == b"abcdef"
        link.send(b"123")
        assert link.recv(5) == b"pinged"
        for _ in range(200):
            link.send(b"x")  # the handler reads none of these
            if pongs:
                break
            threading.Event().wait(0.01)
        assert pongs
        assert link.recv(5) == b"321"
        with pytest.raises(LinkClosed):
            link.recv(5)  # the handler returned: the server closes
        link.close()
    finally:
        close()


def test_a_slow_server_times_out_and_a_refusal_says_its_status():
    async def handler(ws):
        await asyncio.sleep(2)

    port, close = _server(
        handler,
        process_request=lambda c, r: (
            c.respond(401, "no\n") if r.path == "/refuse" else None
        ),
    )
    try:
        link = Link(f"ws://127.0.0.1:{port}", timeout=5)
        with pytest.raises(TimeoutError):
            link.recv(0.05)
        link.close()
        with pytest.raises(InvalidStatus) as e:
            Link(f"ws://127.0.0.1:{port}/refuse", timeout=5)
        assert e.value.response.status_code == 401
        with pytest.raises(ValueError, match="wss://"):
            Link(f"wss://127.0.0.1:{port}", timeout=5)
    finally:
        close()
