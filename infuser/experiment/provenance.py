"""Which environment a checkpoint's data came from, so that `eval`, `diagnose`
and the server build that environment by default, and refuse one whose streams
the policy cannot read with an error naming the field.

A checkpoint's header records the environment's name and the config its data
were collected with (`train(env=...)`). A checkpoint from before it did lies in
its grid's layout (`ENV-PRESET/...`, as `experiment keep` commits it), and the
grid's preset gives the same config."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from infuser.experiment.configs import find_preset
from infuser.experiment.presets import PROTOCOLS
from infuser.learn import runs
from infuser.sim import envs
from infuser.sim.envs.options import option_changes


def env_record(name: str, config: Any) -> dict[str, Any]:
    """What a checkpoint header records of the environment behind its data."""
    fields = config if isinstance(config, Mapping) else dataclasses.asdict(config)
    return {"name": name, "config": dict(fields)}


def recorded_env(path: str | Path, header: Mapping[str, Any]) -> dict[str, Any] | None:
    """The header's environment record, or one rebuilt from the grid directory
    the checkpoint lies in; None when neither says."""
    if header.get("env") is not None:
        return dict(header["env"])
    for d in Path(path).resolve().parents:
        env, preset_name = runs.grid_parts(d)
        exp = find_preset(preset_name) if env in PROTOCOLS else None
        if exp is not None:
            cfg = exp.env_config(env)
            return env_record(
                env, dataclasses.replace(cfg, T=exp.env_protocol(env).Ts[0])
            )
    return None


def checkpoint_env(
    path: str | Path,
    header: Mapping[str, Any],
    env: str | None = None,
    options: Sequence[str] = (),
) -> tuple[str, Any]:
    """The environment to run the checkpoint at `path` in, and its config: the
    recorded one with `options` (NAME=VALUE) applied. `env`, if given, must be
    the recorded one, and no option may change a field that shapes the streams
    (`OBSERVED`) from what the data had. A checkpoint that records nothing runs
    in `env` as `options` make it."""
    record = recorded_env(path, header)
    if record is None:
        if env is None:
            raise ValueError(
                f"{path} does not record the environment its data came from: pass "
                "--env, and --option for each config field its data were "
                "collected with."
            )
        cfg = envs.default_config(env)
        return env, dataclasses.replace(cfg, **option_changes(cfg, options))
    name = record["name"]
    if env is not None and env != name:
        raise ValueError(
            f"--env {env} given, but {path} was trained on {name} data; leave --env "
            "out to run it where it was trained."
        )
    default = envs.default_config(name)
    known = {f.name for f in dataclasses.fields(default)}
    base = dataclasses.replace(
        default, **{k: v for k, v in record["config"].items() if k in known}
    )
    changes = option_changes(base, options)
    clash = [
        f"{k}: the checkpoint's data had {getattr(base, k)!r}, {v!r} given"
        for k, v in changes.items()
        if k in type(base).OBSERVED and v != getattr(base, k)
    ]
    if clash:
        raise ValueError(
            f"{path}: the policy reads streams shaped by these fields, as its data "
            "were collected; " + "; ".join(clash) + "."
        )
    return name, dataclasses.replace(base, **changes)
