"""The policy server's messages: msgpack maps, numpy arrays as raw bytes with
their dtype and shape (as openpi sends them), never pickle. Both the server and
the robot-side client use this module, which needs numpy and msgpack only.

Client to server, each a map with `type`:

    {"type": "sensor", "t": float, "x": array[n]}              one sample
    {"type": "sensor", "t": array[k], "x": array[k, n]}        a batch
    {"type": "image",  "t": float, "pixels": array[h, w, 3]}   with its capture stamp
    {"type": "action", "t": float}                             an action for stamp t
    {"type": "reset"}                                          a new episode
    {"type": "sync"}                                           nothing: an ack
    {"type": "close"}

and optionally `"id"`, echoed in the reply. The server answers an action, any
message it refuses, and any other message that carries an id (so a stream of
samples costs no replies):

    {"type": "hello", "policy": {...}}          first, once, on connecting
    {"type": "ok", "id": ...}                   taken (a message with an id)
    {"type": "action", "id": ..., "t": float, "u": array[m], "image_t": float}
    {"type": "error", "id": ..., "field": str, "message": str}

`image_t` says which image the action's interval started from (its capture
stamp). An error names the field it is about; the connection and the state it
holds go on as if the bad message had never come.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

MESSAGE_TYPES = ("sensor", "image", "action", "reset", "sync", "close")
# Numeric dtypes only: an object array cannot be built from bytes, so a peer can
# never make the other side run code.
_DTYPES = {
    "uint8",
    "int8",
    "int16",
    "int32",
    "int64",
    "uint16",
    "uint32",
    "float16",
    "float32",
    "float64",
}


class ProtocolError(ValueError):
    """A message that does not follow the schema; `field` names where."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        a = np.ascontiguousarray(obj)
        if a.dtype.name not in _DTYPES:
            raise TypeError(f"cannot send an array of dtype {a.dtype}")
        return {
            "__nd__": True,
            "dtype": a.dtype.name,
            "shape": a.shape,
            "data": a.tobytes(),
        }
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot send {type(obj).__name__}")


def pack(message: dict[str, Any]) -> bytes:
    return msgpack.packb(message, default=_encode, use_bin_type=True)


def _decode(obj: dict[Any, Any]) -> Any:
    if obj.get("__nd__") is not True:
        return obj
    dtype, shape, data = obj.get("dtype"), obj.get("shape"), obj.get("data")
    if dtype not in _DTYPES:
        raise ProtocolError(
            "dtype", f"expected one of {sorted(_DTYPES)}, got {dtype!r}"
        )
    if not isinstance(shape, list | tuple) or not all(
        isinstance(d, int) and d >= 0 for d in shape
    ):
        raise ProtocolError("shape", f"expected a list of sizes, got {shape!r}")
    if not isinstance(data, bytes):
        raise ProtocolError("data", "expected the array's raw bytes")
    want = int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
    if len(data) != want:
        raise ProtocolError(
            "data",
            f"{len(data)} bytes for a {dtype} array of shape {list(shape)} "
            f"({want} expected)",
        )
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def unpack(raw: bytes | str) -> dict[str, Any]:
    """A message's map, its arrays decoded; ProtocolError for anything else."""
    if not isinstance(raw, bytes):
        raise ProtocolError("message", "expected a binary msgpack frame, got text")
    try:
        message = msgpack.unpackb(
            raw, object_hook=_decode, raw=False, strict_map_key=True
        )
    except ProtocolError:
        raise
    except Exception as e:  # msgpack raises several unrelated types on bad bytes
        raise ProtocolError(
            "message", f"not valid msgpack ({type(e).__name__})"
        ) from None
    if not isinstance(message, dict):
        raise ProtocolError("message", f"expected a map, got {type(message).__name__}")
    return message


def check_request(message: dict[str, Any]) -> dict[str, Any]:
    """A client message checked against the schema (types and shapes; the
    controller checks what depends on the policy). Returns it, stamps as float
    and arrays as numpy."""
    kind = message.get("type")
    if kind not in MESSAGE_TYPES:
        raise ProtocolError(
            "type", f"expected one of {', '.join(MESSAGE_TYPES)}, got {kind!r}"
        )
    if "id" in message and not isinstance(message["id"], int | str):
        raise ProtocolError("id", f"expected an int or a string, got {message['id']!r}")
    if kind in ("reset", "sync", "close"):
        return message
    t = message.get("t")
    if kind == "sensor":
        x = message.get("x")
        if not isinstance(x, np.ndarray):
            raise ProtocolError("x", "expected an array of samples")
        if isinstance(t, np.ndarray):
            if t.ndim != 1 or x.ndim != 2 or len(t) != len(x):
                raise ProtocolError(
                    "t",
                    f"a batch needs t [k] and x [k, n]; got {t.shape} and {x.shape}",
                )
            if not np.issubdtype(t.dtype, np.floating):
                raise ProtocolError("t", f"expected float stamps, got {t.dtype}")
            return message
        if x.ndim != 1:
            raise ProtocolError("x", f"one sample is [n]; got shape {x.shape}")
    _number("t", t)
    if kind == "image" and not isinstance(message.get("pixels"), np.ndarray):
        raise ProtocolError("pixels", "expected an image array [h, w, 3]")
    return message


def _number(field: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ProtocolError(field, f"expected a number, got {value!r}")
