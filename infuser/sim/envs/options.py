"""An environment config changed by NAME=VALUE options, each read as the type of
the field it replaces (what `--option` takes on the command line)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any


def option_changes(cfg: Any, options: Sequence[str]) -> dict[str, Any]:
    """The fields each NAME=VALUE of `options` sets, typed as `cfg`'s."""
    fields = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}
    changes = {}
    for option in options:
        name, eq, text = option.partition("=")
        if not eq or name not in fields:
            raise ValueError(
                f"--option takes NAME=VALUE with NAME a field of "
                f"{type(cfg).__name__} ({', '.join(fields)}); got {option!r}."
            )
        changes[name] = _value(name, text, fields[name])
    return changes


def with_options(cfg: Any, options: Sequence[str]) -> Any:
    """`cfg` with each NAME=VALUE of `options` replaced."""
    return dataclasses.replace(cfg, **option_changes(cfg, options))


def _value(name: str, text: str, default: Any) -> Any:
    # bool before int: a bool is an int.
    if isinstance(default, bool):
        words = {"true": True, "1": True, "false": False, "0": False}
        if text.lower() not in words:
            raise ValueError(f"--option {name}= takes true or false; got {text!r}.")
        return words[text.lower()]
    try:
        return type(default)(text)
    except (TypeError, ValueError):
        raise ValueError(
            f"--option {name}= takes {type(default).__name__} values; got {text!r}."
        ) from None
