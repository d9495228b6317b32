"""`infuser serve`: a trained policy behind a websocket, one controller per
connection (infuser.deploy.server)."""

from __future__ import annotations

import asyncio
from typing import Any

from infuser.cli.common import console
from infuser.core.config import DROP_MODES


def cmd_serve(args) -> None:
    from infuser.deploy.server import PolicyServer, ServeConfig

    cfg = ServeConfig(
        host=args.host,
        port=args.port,
        token=args.token,
        max_message=args.max_message,
        max_connections=args.max_connections,
        idle_timeout=args.idle_timeout,
        member=args.member,
        T=args.T,
        drop_mode=args.drop_mode,
    )
    server = PolicyServer(args.checkpoint, cfg)
    server.warm_up()
    info = server.info

    def ready(s: Any) -> None:
        port = s.sockets[0].getsockname()[1]
        console.print(
            f"serving {info['model']} on {info['env']} (T = {info['T']}, "
            f"{info['rates_hz']['action']:.0f} Hz actions) at ws://{cfg.host}:{port}",
            highlight=False,
        )
        if args.port_file:
            from pathlib import Path

            Path(args.port_file).write_text(str(port))

    asyncio.run(server.serve_forever(ready))


def add_parser(sub: Any) -> None:
    s = sub.add_parser("serve", help="serve a checkpoint's policy over a websocket")
    s.add_argument("--checkpoint", required=True)
    s.add_argument("--host", default="127.0.0.1")
    s.add_argument("--port", type=int, default=8765, help="0: any free port")
    s.add_argument(
        "--token",
        default=None,
        help="a shared secret clients send (Authorization: Bearer TOKEN); "
        "required to bind anywhere but loopback",
    )
    s.add_argument("--T", type=int, default=None, help="default: the data's")
    s.add_argument("--drop-mode", default="continue", choices=DROP_MODES)
    s.add_argument("--member", type=int, default=0, help="which seed of the ensemble")
    s.add_argument("--max-message", type=int, default=1 << 20, help="bytes")
    s.add_argument("--max-connections", type=int, default=8)
    s.add_argument("--idle-timeout", type=float, default=60.0, help="seconds")
    s.add_argument("--port-file", default=None, help="write the bound port here")
    s.set_defaults(func=cmd_serve)
