"""Whole-file writes that a crash or a full disk never leave half done: the bytes
go to a temporary file in the same directory, are fsynced, then renamed over the
target. Kept free of JAX so that datasets and environments can write their records
without importing it."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any


def write_bytes_atomic(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(e, OSError):
            # A full disk or a failing device: say which file, and that the
            # previous version (if any) was not touched.
            raise OSError(
                e.errno,
                f"{e.strerror}: writing {path} failed; the previous file is intact",
            ) from e
        raise


def write_json_atomic(path: Path, obj: Any) -> None:
    write_bytes_atomic(
        Path(path), (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode()
    )
