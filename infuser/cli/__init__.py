"""The `infuser` command line, one module a command group (`infuser/cli/NAME.py`,
each with its own parser and body); what several share is in `common`."""

from __future__ import annotations

import argparse
import errno
import sys

from infuser.cli import (
    collect,
    data,
    demo,
    diagnose,
    eval,
    experiment,
    expert,
    reference,
    robot,
    serve,
    train,
)
from infuser.cli.common import console
from infuser.learn.compile_cache import enable_compile_cache

# In the order `infuser --help` lists them.
COMMANDS = (
    train,
    collect,
    data,
    eval,
    expert,
    experiment,
    diagnose,
    reference,
    serve,
    robot,
    demo,
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="infuser",
        description="Hybrid continuous-time robot policies: collect multi-rate "
        "demonstrations, train, evaluate and run the paper's grids. Each command "
        "writes to a run directory.",
    )
    sub = p.add_subparsers(dest="command", required=True)
    for command in COMMANDS:
        command.add_parser(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    enable_compile_cache()
    try:
        args.func(args)
    except ValueError as e:
        console.print(f"[red]error:[/red] {e}")
        return 2
    except OSError as e:
        # A full disk or a lost mount: our writers name the file and what is
        # intact; a traceback would bury that.
        if e.errno not in (errno.ENOSPC, errno.EDQUOT, errno.EIO, errno.EROFS):
            raise
        console.print(f"[red]error:[/red] {e}")
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(main())
