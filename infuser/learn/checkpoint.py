"""Checkpoints: one file, a JSON header then Equinox-serialised leaves. No pickle:
loading can only read arrays into a tree whose structure comes from the config.

Layout: MAGIC | u64 header length | header JSON | payload. The header records the
payload's length and SHA-256, so a truncated or corrupted file is refused before a
byte of it is trusted. Writes go to a temporary file in the same directory, are
fsynced, then renamed over the target, so a crash never leaves half a checkpoint.
"""

from __future__ import annotations

import hashlib
import io
import json
import struct
from pathlib import Path
from typing import Any

import equinox as eqx
from jaxtyping import PyTree

from infuser.learn.atomic import write_bytes_atomic

MAGIC = b"INFUSER-CKPT\x01"
FORMAT = 1


class CheckpointError(ValueError):
    """A checkpoint file that is missing, truncated, corrupted or of another format."""


_KINDS = {
    int: "an integer",
    str: "a string",
    dict: "an object",
    list: "a list",
    float: "a number",
    type(None): "null",
}


def header_field(path: Path | str, header: dict[str, Any], name: str, *kinds: type):
    """`header[name]`, refused with a CheckpointError naming the field when it is
    absent or of none of `kinds` (a header can be valid JSON yet hand-edited or
    written by another tool)."""
    if name not in header:
        raise CheckpointError(f"{path}: the header has no {name!r} field.")
    value = header[name]
    # JSON has one number type: an int is a valid float, a bool is not an int.
    ok = any(
        isinstance(value, k) and not (isinstance(value, bool) and k is not bool)
        for k in (*kinds, *((int,) if float in kinds else ()))
    )
    if not ok:
        raise CheckpointError(
            f"{path}: header field {name!r} should be "
            f"{' or '.join(_KINDS.get(k, k.__name__) for k in kinds)}, "
            f"found {type(value).__name__} {value!r:.60}."
        )
    return value


def save(path: str | Path, header: dict[str, Any], tree: PyTree) -> None:
    buf = io.BytesIO()
    eqx.tree_serialise_leaves(buf, tree)
    payload = buf.getvalue()
    full = dict(header)
    full["format"] = FORMAT
    full["payload_bytes"] = len(payload)
    full["payload_sha256"] = hashlib.sha256(payload).hexdigest()
    head = json.dumps(full, sort_keys=True).encode()
    write_bytes_atomic(
        Path(path), MAGIC + struct.pack("<Q", len(head)) + head + payload
    )


def read(path: str | Path) -> tuple[dict[str, Any], bytes]:
    """The header and the verified payload of a checkpoint file."""
    path = Path(path)
    return _parse(path, _file_bytes(path))


def read_verified_bytes(path: str | Path) -> bytes:
    """A checkpoint file's bytes, read once and verified, to copy it whole: a file
    replaced between a check and a later read could not slip through."""
    path = Path(path)
    data = _file_bytes(path)
    _parse(path, data)
    return data


def _file_bytes(path: Path) -> bytes:
    if not path.is_file():
        raise CheckpointError(f"No checkpoint at {path}.")
    return path.read_bytes()


def _parse(path: Path, data: bytes) -> tuple[dict[str, Any], bytes]:
    n = len(MAGIC)
    if data[:n] != MAGIC:
        raise CheckpointError(
            f"{path} is not an infuser checkpoint: expected it to start with "
            f"{MAGIC!r}, found {data[:n]!r}."
        )
    if len(data) < n + 8:
        raise CheckpointError(f"{path} is truncated: it ends inside the header length.")
    (hlen,) = struct.unpack("<Q", data[n : n + 8])
    head_end = n + 8 + hlen
    if len(data) < head_end:
        raise CheckpointError(
            f"{path} is truncated: header of {hlen} bytes, file has {len(data)}."
        )
    try:
        header = json.loads(data[n + 8 : head_end])
    except ValueError as e:
        raise CheckpointError(f"{path} has a corrupted header: {e}.") from None
    if not isinstance(header, dict):
        raise CheckpointError(
            f"{path}: the header should be a JSON object, found "
            f"{type(header).__name__}."
        )
    if header.get("format") != FORMAT:
        raise CheckpointError(
            f"{path} has checkpoint format {header.get('format')!r}; "
            f"this version reads format {FORMAT}."
        )
    payload = data[head_end:]
    want = header_field(path, header, "payload_bytes", int)
    digest = header_field(path, header, "payload_sha256", str)
    if len(payload) != want:
        raise CheckpointError(
            f"{path} is truncated or padded: expected {want} payload bytes, "
            f"found {len(payload)}."
        )
    if hashlib.sha256(payload).hexdigest() != digest:
        raise CheckpointError(f"{path} is corrupted: payload checksum mismatch.")
    return header, payload


def restore(payload: bytes, like: PyTree) -> PyTree:
    """Read the payload's leaves into a tree of the structure of `like`."""
    try:
        return eqx.tree_deserialise_leaves(io.BytesIO(payload), like)
    except Exception as e:  # numpy raises several types on mismatched data
        raise CheckpointError(
            f"Checkpoint payload does not match the model its header describes: {e}"
        ) from None
