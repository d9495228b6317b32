"""The policy server (`infuser serve`): one `Controller` per connection, over
websockets with msgpack messages (`protocol`), never pickle.

An image's embedding runs in a worker thread, off the action path, started once
the action asked with the image has been answered (so the two never share the
CPU): an action asked for before it is ready comes from the interval in
progress. Once it is
ready, between messages, the new interval starts at the image's capture stamp,
caught up over the samples already received (`Controller.embedded_image`, then
`Controller.catch_up`), so the next action costs one step like any other. An action
message with `"sync": true` waits instead for every image stamped at or before
it: lock-step driving, where the actions must be the evaluator's. An episode's
first action always waits for its first image: it has nothing else to act from.

Limits: the server binds to 127.0.0.1 unless told otherwise, and anywhere else
only with a token (`Authorization: Bearer TOKEN`, compared in constant time);
messages over `max_message` bytes get an error, more than `max_connections` at
once are refused at the handshake, and a connection idle for `idle_timeout`
seconds is closed.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import functools
import hashlib
import hmac
import http
import socket
from pathlib import Path
from typing import Any

import numpy as np
from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from infuser.deploy.controller import Controller, Programs
from infuser.deploy.protocol import ProtocolError, check_request, pack, unpack
from infuser.experiment.provenance import checkpoint_env
from infuser.learn.ensemble import load_policy, member

LOOPBACK = ("127.0.0.1", "localhost", "::1")


@dataclasses.dataclass(frozen=True)
class ServeConfig:
    host: str = "127.0.0.1"
    port: int = 8765
    token: str | None = None
    max_message: int = 1 << 20
    max_connections: int = 8
    idle_timeout: float = 60.0
    member: int = 0
    T: int | None = None  # control steps between images; default: the data's
    drop_mode: str = "continue"

    def __post_init__(self) -> None:
        if self.host not in LOOPBACK and not self.token:
            raise ValueError(
                f"Serving on {self.host} reaches beyond this machine: give a --token "
                "(a shared secret the clients send) or bind to 127.0.0.1."
            )
        if (
            self.max_message < 1024
            or self.max_connections < 1
            or self.idle_timeout <= 0
        ):
            raise ValueError(
                "max_message must be >= 1024 bytes, max_connections >= 1 and "
                f"idle_timeout > 0; got {self.max_message}, {self.max_connections}, "
                f"{self.idle_timeout}."
            )


def describe(checkpoint: str | Path, header: dict[str, Any], cfg: ServeConfig) -> dict:
    """The hello message's policy: its streams, rates, action spec and T."""
    env, env_cfg = checkpoint_env(checkpoint, header)
    p = header["policy"]
    dt = float(env_cfg.control_dt)
    T = cfg.T or int(env_cfg.T)
    digest = hashlib.sha256(Path(checkpoint).read_bytes()).hexdigest()
    return {
        "env": env,
        "env_config": dataclasses.asdict(env_cfg),
        "model": p["model"],
        "image_shape": list(p["image_shape"]),
        "sensor_dim": p["sensor_dim"],
        "samples_per_step": p["samples_per_step"],
        "action": dict(p["action"]),
        "control_dt": dt,
        "T": T,
        "rates_hz": {
            "sensor": p["samples_per_step"] / dt,
            "action": 1.0 / dt,
            "image": 1.0 / (T * dt),
        },
        "drop_mode": cfg.drop_mode,
        "member": cfg.member,
        "checkpoint_sha256": digest,
    }


class PolicyServer:
    def __init__(self, checkpoint: str | Path, cfg: ServeConfig = ServeConfig()):
        ensemble, header = load_policy(checkpoint)
        if not 0 <= cfg.member < header["ensemble"]:
            raise ValueError(
                f"--member {cfg.member}: the checkpoint holds members 0 to "
                f"{header['ensemble'] - 1}."
            )
        self.cfg = cfg
        self.policy = member(ensemble, cfg.member)
        self.info = describe(checkpoint, header, cfg)
        self.connections = 0
        # One thread: images embed in order, and beside the loop that answers
        # actions.
        self._embedder = concurrent.futures.ThreadPoolExecutor(1)
        self._programs: Programs | None = None

    def controller(self) -> Controller:
        ctrl = Controller(
            self.policy,
            control_dt=self.info["control_dt"],
            image_period=self.info["T"],
            drop_mode=self.cfg.drop_mode,  # type: ignore[arg-type]
            programs=self._programs,
        )
        self._programs = ctrl.programs
        return ctrl

    def warm_up(self) -> None:
        """Compile every path once, before the first client waits on it: a step
        over a control step's samples, an image in time, and one caught up."""
        c = self.controller()
        img = np.zeros(self.info["image_shape"], np.uint8)
        x = np.zeros(self.info["sensor_dim"], np.float32)
        dt, N = self.info["control_dt"], self.info["samples_per_step"]
        c.sensor(0.0, x)
        c.image(0.0, img)
        c.action(0.0)
        for k in range(1, 5):
            for i in range(1, N + 1):
                c.sensor((k - 1 + i / N) * dt, x)
            if k == 2:
                c.embedded_image(k * dt, c.embed(img))
            if k == 4:
                c.embedded_image(3 * dt, c.embed(img))
            c.action(k * dt)

    # -- the connection ----------------------------------------------------------

    def _check_request(self, connection: ServerConnection, request: Any) -> Any:
        if self.cfg.token is not None:
            got = request.headers.get("Authorization", "")
            want = f"Bearer {self.cfg.token}"
            if not hmac.compare_digest(got.encode(), want.encode()):
                return connection.respond(
                    http.HTTPStatus.UNAUTHORIZED, "a valid token is required\n"
                )
        if self.connections >= self.cfg.max_connections:
            return connection.respond(
                http.HTTPStatus.SERVICE_UNAVAILABLE,
                f"at most {self.cfg.max_connections} connections\n",
            )
        return None

    async def handle(self, ws: ServerConnection) -> None:
        self.connections += 1
        sock = ws.transport.get_extra_info("socket")
        if sock is not None:  # replies go out at once (no Nagle delay)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        session = _Session(self, asyncio.get_running_loop())
        try:
            await ws.send(pack({"type": "hello", "policy": self.info}))
            while True:
                try:
                    raw = await asyncio.wait_for(ws.recv(), self.cfg.idle_timeout)
                except TimeoutError:
                    await ws.close(1000, "idle")
                    return
                reply = await session.answer(raw)
                if reply is None:
                    continue
                await ws.send(pack(reply))
                session.start_embedding()
                if reply.get("closing"):
                    await ws.close(1000, "closed by the client")
                    return
        except ConnectionClosed:
            return
        finally:
            # Its controller and pending images go with the session.
            session.embedding.clear()
            session._unstarted.clear()
            self.connections -= 1

    async def serve_forever(self, ready: Any = None) -> None:
        async with serve(
            self.handle,
            self.cfg.host,
            self.cfg.port,
            process_request=self._check_request,
            # Frames up to twice the limit are read and answered with an error
            # naming the size; larger ones close the connection.
            max_size=2 * self.cfg.max_message,
            compression=None,
        ) as server:
            if ready is not None:
                ready(server)
            await server.serve_forever()


def _field(message: dict[str, Any], text: str) -> str:
    kind = message.get("type")
    if any(w in text for w in ("timestamp", "not after", "older than", "before")):
        return "t"
    return {"sensor": "x", "image": "pixels"}.get(str(kind), "t")


# The longest an image waits for its action's reply before it starts embedding.
EMBED_AFTER_S = 0.002


def _settle(fut: asyncio.Future[Any], done: asyncio.Future[Any]) -> None:
    if fut.done():  # dropped by a reset meanwhile
        return
    if done.cancelled():
        fut.cancel()
    elif (error := done.exception()) is not None:
        fut.set_exception(error)
    else:
        fut.set_result(done.result())


class _Session:
    """One connection's controller and the images still embedding."""

    def __init__(self, server: PolicyServer, loop: asyncio.AbstractEventLoop):
        self.server, self.loop = server, loop
        self.ctrl = server.controller()
        self.embedding: list[tuple[float, asyncio.Future[Any]]] = []
        self._unstarted: list[tuple[np.ndarray, asyncio.Future[Any]]] = []
        self.last_image_t = -np.inf
        self.dropped_images = 0

    async def answer(self, raw: Any) -> dict[str, Any] | None:
        """The reply to a message, or None for one taken that needs none."""
        mid, message = None, {}
        try:
            limit = self.server.cfg.max_message
            if len(raw) > limit:
                raise ProtocolError(
                    "message", f"{len(raw)} bytes, over the limit of {limit}"
                )
            message = unpack(raw)
            # Echoed even when the rest of the message is refused, so that the
            # client can tell which of its messages the error is about.
            if isinstance(message.get("id"), int | str):
                mid = message["id"]
            reply = await self._dispatch(check_request(message))
        except ProtocolError as e:
            reply = {"type": "error", "field": e.field, "message": e.message}
        except ValueError as e:
            # The controller's own checks, which name what they refused.
            reply = {
                "type": "error",
                "field": _field(message, str(e)),
                "message": str(e),
            }
        if mid is not None:
            reply["id"] = mid
        elif reply["type"] == "ok" and not reply.get("closing"):
            return None
        return reply

    async def _dispatch(self, m: dict[str, Any]) -> dict[str, Any]:
        kind = m["type"]
        if kind == "sensor":
            self._sensor(m["t"], m["x"])
            return {"type": "ok"}
        if kind == "image":
            self._image(float(m["t"]), m["pixels"])
            return {"type": "ok"}
        if kind == "action":
            t = float(m["t"])
            # An episode's first action has no interval to act from: it waits for
            # the first image, as does every action in lock step.
            if m.get("sync") or not self.ctrl.started:
                self.start_embedding()
                for stamp, fut in list(self.embedding):
                    if stamp <= t + self.ctrl.eps:
                        await asyncio.wait([fut])
            self._apply_ready()
            u = self.ctrl.action(t)
            return {"type": "action", "t": t, "u": u, "image_t": self.ctrl.image_t}
        if kind == "reset":
            self.embedding.clear()
            self._unstarted.clear()
            self.ctrl.reset()
            self.last_image_t = -np.inf
            return {"type": "ok"}
        if kind == "sync":
            return {"type": "ok"}
        return {"type": "ok", "closing": True}

    def _sensor(self, t: Any, x: np.ndarray) -> None:
        n = self.ctrl.policy.config.sensor_dim
        if isinstance(t, np.ndarray):
            # A batch is checked whole first, so that none of it or all is taken.
            if x.shape != (len(t), n):
                raise ProtocolError("x", f"expected shape {(len(t), n)}, got {x.shape}")
            if not (np.all(np.isfinite(t)) and np.all(np.diff(t) > 0)):
                raise ProtocolError(
                    "t", "a batch's stamps must be finite and increasing"
                )
            if np.issubdtype(x.dtype, np.floating) and not np.all(np.isfinite(x)):
                raise ProtocolError("x", "NaN or inf values; the batch was rejected")
            for ti, xi in zip(t.tolist(), x, strict=True):
                self.ctrl.sensor(ti, xi)
        else:
            self.ctrl.sensor(t, x)

    def _image(self, t: float, pixels: np.ndarray) -> None:
        if not t > self.last_image_t:
            raise ProtocolError(
                "t",
                f"image at t={t} is not after the previous image at "
                f"t={self.last_image_t}; timestamps must be strictly increasing",
            )
        pixels = self.ctrl.check_image(t, pixels)
        self.last_image_t = t
        fut = self.loop.create_future()
        # Taken as soon as it is ready, between messages: a late image's catch-up
        # then happens before the next action asks, not on its path.
        fut.add_done_callback(lambda _: self._apply_ready())
        self.embedding.append((t, fut))
        # Started once the action that a robot asks with its image has been
        # answered, so that the two never share the CPU; at the latest after
        # EMBED_AFTER_S if no reply goes out.
        self._unstarted.append((pixels, fut))
        self.loop.call_later(EMBED_AFTER_S, self.start_embedding)

    def start_embedding(self) -> None:
        """Send every image not yet embedding to the embedding thread."""
        for pixels, fut in self._unstarted:
            inner = self.loop.run_in_executor(
                self.server._embedder, self.ctrl.embed, pixels
            )
            inner.add_done_callback(functools.partial(_settle, fut))
        self._unstarted.clear()

    def _apply_ready(self) -> None:
        """Hand the controller every embedding that is ready, in stamp order."""
        while self.embedding and self.embedding[0][1].done():
            t, fut = self.embedding.pop(0)
            if fut.cancelled() or fut.exception() is not None:
                self.dropped_images += 1
                continue
            try:
                self.ctrl.embedded_image(t, fut.result())
            except ValueError:
                # Checked on arrival; only what came since can make it too old.
                self.dropped_images += 1
                continue
            self.ctrl.catch_up()
