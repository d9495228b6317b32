"""The robot-side client of `infuser serve`: numpy, msgpack and websockets, no JAX, so
it runs in a robot's own control process.

    with PolicyClient("ws://127.0.0.1:8765", safe="hold") as client:
        client.reset()
        client.sensor(t, x)            # one sample, or stamps [k] and x [k, n]
        client.image(t, pixels)        # stamped when it was taken
        a = client.action(t)           # a.u, a.image_t, a.safe, a.latency_s

The connection is read in the caller's thread (`infuser.deploy.link`): nothing runs
between calls, and a reply costs no hand-over from a reader thread. Sensors and
images are sent without waiting (the server answers them only to refuse
them); an error the server sent is read with the next reply and kept in `errors`,
and `flush` waits for the server to have taken everything sent and raises the first.
While the server cannot be reached, or has not answered an action within
`timeout_s`, `action` returns the safe action (`safe="hold"`: the last action
received; `"zero"`: zeros) with `a.safe` set and the reason in `a.note`; it tries to
reconnect at most every `retry_s`, and skips a reply that comes too late. A
reconnected server holds a fresh controller: the client says so (`a.note`) and keeps
returning the safe action until `reset()` starts a new episode.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np

from infuser.deploy.link import InvalidStatus, Link
from infuser.deploy.protocol import pack, unpack

__all__ = ["Action", "PolicyClient", "ServerError"]


class ServerError(RuntimeError):
    """The server refused a message; `field` names what it was about."""

    def __init__(self, reply: dict[str, Any]):
        super().__init__(f"{reply.get('field')}: {reply.get('message')}")
        self.field = reply.get("field")
        self.reply = reply


@dataclasses.dataclass(frozen=True)
class Action:
    u: np.ndarray
    t: float
    image_t: float | None  # the capture stamp of the image its interval used
    safe: bool = False  # True: the configured safe action, not the policy's
    note: str = ""
    latency_s: float = 0.0


class PolicyClient:
    def __init__(
        self,
        url: str,
        *,
        token: str | None = None,
        safe: str = "hold",
        timeout_s: float = 2.0,
        retry_s: float = 0.5,
    ):
        if safe not in ("hold", "zero"):
            raise ValueError(f"safe must be 'hold' or 'zero', got {safe!r}.")
        self.url, self.token, self.safe = url, token, safe
        self.timeout_s, self.retry_s = timeout_s, retry_s
        self.errors: list[ServerError] = []
        self.policy: dict[str, Any] | None = None
        self._ws: Link | None = None
        self._id = 0  # of the last message that asked for a reply
        self._next_try = 0.0
        self._fresh = False  # connected to a server whose episode we never reset
        self._last_u: np.ndarray | None = None
        self._connect()

    # -- connection ------------------------------------------------------------

    def _connect(self) -> bool:
        headers = {"Authorization": f"Bearer {self.token}"} if self.token else None
        try:
            self._ws = Link(self.url, headers=headers, timeout=self.timeout_s)
            hello = unpack(self._ws.recv(timeout=self.timeout_s))
        except InvalidStatus as e:
            raise ConnectionRefusedError(
                f"{self.url} refused the connection: HTTP {e.response.status_code} "
                f"{e.response.body.decode(errors='replace').strip()}"
            ) from None
        except (OSError, TimeoutError):
            if self._ws is not None:
                self._ws.close()
            self._ws = None
            self._next_try = time.monotonic() + self.retry_s
            return False
        self.policy = hello["policy"]
        self._fresh = True
        return True

    @property
    def connected(self) -> bool:
        return self._ws is not None

    def _send(self, message: dict[str, Any]) -> bool:
        if self._ws is None and time.monotonic() >= self._next_try:
            self._connect()
        if self._ws is None:
            return False
        try:
            self._ws.send(pack(message))
        except OSError:
            self._lost()
            return False
        return True

    def _lost(self) -> None:
        if self._ws is not None:
            self._ws.close()
        self._ws = None
        self._next_try = time.monotonic() + self.retry_s

    def _reply(self, mid: int) -> dict[str, Any] | None:
        """The reply to message `mid`; errors about earlier messages on the way
        are kept in `errors`. None if the connection went."""
        deadline = time.monotonic() + self.timeout_s
        while self._ws is not None:
            try:
                left = max(deadline - time.monotonic(), 0.0)
                reply = unpack(self._ws.recv(timeout=left))
            except TimeoutError:
                # Late, not gone: the reply will be skipped when it comes.
                return None
            except OSError:
                self._lost()
                return None
            if reply.get("id") == mid:
                return reply
            if reply["type"] == "error":
                self.errors.append(ServerError(reply))
        return None

    # -- messages ----------------------------------------------------------------

    def sensor(self, t: float | np.ndarray, x: np.ndarray) -> None:
        t = np.asarray(t, np.float64) if np.ndim(t) else float(t)
        self._send({"type": "sensor", "t": t, "x": np.asarray(x, np.float32)})

    def image(self, t: float, pixels: np.ndarray) -> None:
        self._send({"type": "image", "t": float(t), "pixels": np.asarray(pixels)})

    def action(self, t: float, *, sync: bool = False) -> Action:
        """The action for stamp t. `sync`: wait for every image sent with a stamp
        at or before t (lock-step driving); else never wait for one."""
        start = time.perf_counter()
        if self._ws is None and time.monotonic() >= self._next_try:
            self._connect()
        if self._ws is None:
            return self._safe(t, "server unreachable")
        if self._fresh and self._last_u is not None:
            return self._safe(t, "reconnected: reset() to start a new episode")
        self._id += 1
        if not self._send(
            {"type": "action", "t": float(t), "sync": sync, "id": self._id}
        ):
            return self._safe(t, "connection lost")
        reply = self._reply(self._id)
        if reply is None:
            why = "connection lost" if self._ws is None else "no reply in time"
            return self._safe(t, why)
        if reply["type"] == "error":
            raise ServerError(reply)
        self._last_u = np.asarray(reply["u"])
        return Action(
            self._last_u,
            float(reply["t"]),
            float(reply["image_t"]),
            latency_s=time.perf_counter() - start,
        )

    def _safe(self, t: float, why: str) -> Action:
        dim = 2
        if self.policy is not None:
            a = self.policy["action"]
            dim = int(a["continuous"]) + int(a["binary"])
        if self.safe == "hold" and self._last_u is not None:
            u = self._last_u
        else:
            u = np.zeros(dim, np.float32)
        return Action(u, float(t), None, safe=True, note=why)

    def reset(self) -> None:
        """A new episode: the server's controller forgets everything."""
        self._id += 1
        if self._send({"type": "reset", "id": self._id}):
            if self._reply(self._id) is not None:
                self._fresh = False
            self.flush()

    def flush(self) -> None:
        """Wait until the server has taken everything sent; raise the first error
        it sent since the last flush."""
        self._id += 1
        if self._send({"type": "sync", "id": self._id}):
            self._reply(self._id)
        errors, self.errors = self.errors, []
        if errors:
            raise errors[0]

    def close(self) -> None:
        if self._ws is not None:
            try:
                self._send({"type": "close"})
                self._ws.close()
            except OSError:
                pass
        self._ws = None

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
