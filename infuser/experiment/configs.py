"""Presets as data. A handful of presets live in code (`presets.CODE_PRESETS`);
every research variant is a TOML file under `configs/`, named by its file:

    # Why this variant exists and what it scored (comments are the point).
    base = "cpu-converged"        # a preset in code, or another file's name
    memory = 16                   # the ExperimentPreset fields it changes
    max_seconds = "none"          # TOML has no null: "none" clears a field
    [env_overrides.vbic]          # mapping fields merge key by key
    proprio_in_stream = true
    [[dagger.vbic]]               # DAgger rounds: a list, replacing the base's
    source = "..."
    episodes = 1500

A file may instead hold only `alias = "NAME"`: a readable name (`vbic-best`)
for another preset, which keeps that preset's own name, so its grid directory
and committed results are the same.

`--set FIELD=VALUE` changes a resolved preset (dots reach into mappings:
`--set per_env.cc.solver=rk4`); VALUE is read as TOML, a bare word as a
string, and `none` clears a field that may be unset. The result is named after
the preset and its changes, so its runs never mix with the preset's own.
"""

from __future__ import annotations

import dataclasses
import re
import tomllib
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from infuser.experiment.presets import CODE_PRESETS, Dagger, ExperimentPreset

CONFIGS = Path(__file__).resolve().parents[2] / "configs"

# Fields whose values are per-environment mappings, merged key by key.
_MAPPINGS = ("dart", "expert", "dagger", "env_overrides", "protocol_overrides")
_FIELDS = {f.name for f in dataclasses.fields(ExperimentPreset)} - {"name"}


def preset_names() -> list[str]:
    """Every name `get_preset` takes: those in code, then the files'."""
    files = sorted(p.stem for p in CONFIGS.glob("*.toml"))
    return [*CODE_PRESETS, *(n for n in files if n not in CODE_PRESETS)]


def summary(name: str) -> str:
    """A preset's first sentence of explanation: its file's opening comment's,
    or the code preset's role."""
    if name in CODE_PRESETS:
        return _CODE_ROLES[name]
    words = []
    for line in (CONFIGS / f"{name}.toml").read_text().splitlines():
        if not line.startswith("#"):
            break
        words.append(line.lstrip("#").strip())
    text = " ".join(words)
    end = re.search(r"\.(\s|$)", text)
    return text[: end.start() + 1] if end else text


_CODE_ROLES = {
    "paper": "The published widths and lengths, for a GPU.",
    "cpu": "Sized for a 2-core machine: 200 episodes, 1000 T0 steps.",
    "cpu-converged": "Each run to its held-out stall or budget; final evaluations.",
    "smoke": "For the tests: a grid in seconds.",
}


def get_preset(ref: str, overrides: Sequence[str] = ()) -> ExperimentPreset:
    """The preset named `ref` (in code or `configs/NAME.toml`), or read from the
    file `ref` (a path ending in .toml), with each `--set` override applied."""
    preset = _resolve(ref, ())
    return with_overrides(preset, overrides) if overrides else preset


def find_preset(name: str) -> ExperimentPreset | None:
    """The preset a grid directory is named after; None if no longer defined."""
    try:
        return _resolve(name, ())
    except ValueError:
        return None


def _resolve(ref: str, seen: tuple[Path, ...]) -> ExperimentPreset:
    if ref in CODE_PRESETS:
        return CODE_PRESETS[ref]
    path = Path(ref) if ref.endswith(".toml") else CONFIGS / f"{ref}.toml"
    if not path.is_file():
        raise ValueError(
            f"Unknown experiment preset {ref!r}: expected a preset name "
            f"({', '.join(preset_names())}) or a .toml file."
        )
    path = path.resolve()
    if path in seen:
        chain = " -> ".join(p.stem for p in (*seen, path))
        raise ValueError(f"Preset files refer to each other in a loop: {chain}.")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{path}: not valid TOML ({e}).") from None
    if "alias" in data:
        if set(data) != {"alias"} or not isinstance(data["alias"], str):
            raise ValueError(
                f'{path}: an alias file holds only alias = "NAME"; got keys '
                f"{sorted(data)}."
            )
        return _resolve(data["alias"], (*seen, path))
    base = data.pop("base", None)
    if not isinstance(base, str):
        raise ValueError(
            f'{path}: expected base = "NAME" (the preset it changes); got {base!r}.'
        )
    return _apply(_resolve(base, (*seen, path)), data, path.stem, str(path))


def with_overrides(
    preset: ExperimentPreset, overrides: Sequence[str]
) -> ExperimentPreset:
    """`preset` with each FIELD=VALUE of `overrides` applied, named after them."""
    changes: dict[str, Any] = {}
    for item in overrides:
        key, eq, text = item.partition("=")
        parts = key.split(".")
        if not eq or not all(parts):
            raise ValueError(
                f"--set takes FIELD=VALUE (FIELD dotted into a mapping, e.g. "
                f"per_env.cc.solver=rk4); got {item!r}."
            )
        at = changes
        for part in parts[:-1]:
            at = at.setdefault(part, {})
            if not isinstance(at, dict):
                raise ValueError(f"--set {item!r}: {part} is set to a value already.")
        at[parts[-1]] = _value(text)
    label = "+".join(re.sub(r"[^A-Za-z0-9._=-]", "_", o) for o in overrides)
    return _apply(preset, changes, f"{preset.name}+{label}", "--set")


def _value(text: str) -> Any:
    if text == "none":
        return None
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text  # a bare word: a string


def _apply(
    base: ExperimentPreset, changes: Mapping[str, Any], name: str, where: str
) -> ExperimentPreset:
    unknown = sorted(set(changes) - _FIELDS)
    if unknown:
        raise ValueError(
            f"{where}: {', '.join(unknown)} not a preset field; expected some of "
            f"{', '.join(sorted(_FIELDS))}."
        )
    new = {k: _field(k, v, getattr(base, k), where) for k, v in changes.items()}
    try:
        return dataclasses.replace(base, name=name, **new)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: {e}") from None


def _field(field: str, value: Any, current: Any, where: str) -> Any:
    if field == "per_env":
        envs = _mapping(field, value, where)
        return _merge(
            current,
            {
                env: {
                    k: _scalar(f"per_env.{env}.{k}", k, v, where)
                    for k, v in _mapping(f"per_env.{env}", fields, where).items()
                }
                for env, fields in envs.items()
            },
        )
    if field == "dagger":
        rounds = _mapping(field, value, where)
        try:
            return {
                **current,
                **{env: tuple(Dagger(**r) for r in rs) for env, rs in rounds.items()},
            }
        except TypeError as e:
            raise ValueError(
                f"{where}: dagger rounds take source, episodes, beta and model ({e})."
            ) from None
    if field in _MAPPINGS:
        return _merge(current, _mapping(field, value, where))
    return _scalar(field, field, value, where)


def _mapping(label: str, value: Any, where: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise ValueError(f"{where}: {label} takes a table; got {value!r}.")
    return value


def _merge(base: Mapping[str, Any], changes: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in changes.items():
        old = out.get(k)
        out[k] = (
            _merge(old, v) if isinstance(v, dict) and isinstance(old, Mapping) else v
        )
    return out


_HINTS = typing.get_type_hints(ExperimentPreset)


def _scalar(label: str, field: str, value: Any, where: str) -> Any:
    """`value` as preset field `field` takes it, or an error naming `label`."""
    if field not in _HINTS or field in ("name", "per_env", *_MAPPINGS):
        raise ValueError(f"{where}: {label} is not a field a preset can set here.")
    hint = _HINTS[field]
    optional = type(None) in typing.get_args(hint)
    kinds = [t for t in typing.get_args(hint) or (hint,) if t is not type(None)]
    # TOML has no null: in a file, the string "none" clears an optional field.
    if optional and (value is None or value == "none"):
        return None
    if field == "drop_grid":
        if isinstance(value, list) and all(_number(x) for x in value):
            return tuple(float(x) for x in value)
    elif kinds == [float] and _number(value):
        return float(value)
    elif kinds == [int] and isinstance(value, int) and not isinstance(value, bool):
        return value
    elif kinds == [bool] and isinstance(value, bool):
        return value
    elif kinds == [str] and isinstance(value, str):
        return value
    expected = " or ".join(getattr(t, "__name__", str(t)) for t in kinds)
    raise ValueError(
        f"{where}: {label} takes {expected}{' or none' if optional else ''}; got "
        f"{value!r}."
    )


def _number(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)
