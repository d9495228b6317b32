"""The report's opening: each environment at its best preset in the layout of the
paper's Table, under both protocols, and every departure from the paper listed
once, with the preset file whose comments say where it was measured.

An environment's best preset is the one its `{env}-best` alias names
(`configs/bic-best.toml`); the other grids of that environment (the `cpu` scale,
the ablations) go to a second file, each with the line its preset gives for
why it exists.
"""

from __future__ import annotations

import dataclasses
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from infuser.core.config import MODEL_NAMES
from infuser.experiment.configs import CONFIGS, find_preset
from infuser.experiment.presets import CODE_PRESETS, ExperimentPreset
from infuser.report.tables import (
    claim,
    paper_protocol_table,
    scale_line,
    throttled_tables,
    versus,
)

# The order of the paper's Dropped-BC figure, top to bottom.
ENVS = ("cc", "bic", "vbic")
TITLES = {"cc": "Cloth-Covering", "bic": "Ball-in-Cup", "vbic": "variable Ball-in-Cup"}
# Fields that are no departure from the paper's method: the protocols beyond it
# (Delayed-BC, ACT) and how often the held-out loss is read.
_BEYOND = {"delay_grid", "delay_finetune", "act", "held_out_every", "drop_grid"}
# Per-environment mappings: an environment's entry is its value.
_PER_ENV = ("dart", "expert", "dagger")
_NESTED = ("env_overrides", "protocol_overrides", "per_env")
_CODE = Path(__file__).resolve().parents[1] / "experiment" / "presets.py"


def best_presets() -> dict[str, str]:
    """env -> the name of the preset its `{env}-best` alias resolves to."""
    out = {}
    for env in ENVS:
        preset = find_preset(f"{env}-best")
        if preset is not None:
            out[env] = preset.name
    return out


def _values(p: ExperimentPreset, env: str) -> dict[str, Any]:
    """What a preset sets for `env`, field by field, with the environment's config
    and protocol fields under their own names."""
    e = p.for_env(env)
    out: dict[str, Any] = {}
    for f in dataclasses.fields(e):
        if f.name in ("name", *_BEYOND, *_NESTED):
            continue
        v = getattr(e, f.name)
        out[f.name] = v.get(env) if f.name in _PER_ENV else v
    for prefix, cfg in (("env", e.env_config(env)), ("protocol", e.env_protocol(env))):
        for f in dataclasses.fields(cfg):
            out[f"{prefix}.{f.name}"] = getattr(cfg, f.name)
    return out


def _origin(name: str, field: str, env: str, root: Path) -> str:
    """The preset file, relative to `root`, that sets `field` for `env` (walking
    each file's `base`), or the module of the presets in code."""
    key = field.split(".")[-1]
    nested = {"env": "env_overrides", "protocol": "protocol_overrides"}
    while name not in CODE_PRESETS:
        path = CONFIGS / f"{name}.toml"
        try:
            data = tomllib.loads(path.read_text())
        except (OSError, tomllib.TOMLDecodeError):
            break
        if "alias" in data:
            name = data["alias"]
            continue
        if "." in field:
            sets = key in data.get(nested[field.split(".")[0]], {}).get(env, {})
        else:
            sets = key in data or key in data.get("per_env", {}).get(env, {})
        if sets:
            return _relative(path, root)
        name = data.get("base", "")
    return _relative(_CODE, root)


def _relative(path: Path, root: Path) -> str:
    top, root = CONFIGS.parent, root.resolve()
    depth = len(root.relative_to(top).parts) if root.is_relative_to(top) else 0
    return "../" * depth + str(path.relative_to(top))


def departures(env: str, name: str, out: Path) -> list[str]:
    """Every field where `name`, as `env`'s grid runs it, differs from the
    `paper` preset, linked to the file that sets it."""
    preset = find_preset(name)
    if preset is None:
        return [f"- preset `{name}` is no longer defined"]
    ours, paper = _values(preset, env), _values(CODE_PRESETS["paper"], env)
    lines = []
    for field, v in ours.items():
        if v == paper.get(field):
            continue
        link = _origin(name, field, env, out)
        lines.append(
            f"- `{field}`: {_show(v)} (the paper: {_show(paper.get(field))}), "
            f"set in [{Path(link).name}]({link})"
        )
    return lines


def _show(v: Any) -> str:
    if isinstance(v, tuple) and v and dataclasses.is_dataclass(v[0]):
        return "; ".join(
            f"{d.episodes} episodes from `{d.source}`"
            if hasattr(d, "source")
            else str(d)
            for d in v
        )
    return "unset" if v is None else f"`{v}`"


def headline(env: str, name: str, res, pp: dict[str, Any]) -> list[str]:
    """One environment's table at its best preset: r_max ours, under the paper's
    protocol and the paper's; r_Σ ours and the paper's; the paper's claim under
    both protocols; ACT where it ran."""
    preset = find_preset(name)
    lines = [
        f"### {TITLES.get(env, env)} (`{env}`), preset `{name}` (`{env}-best`)",
        "",
    ]
    if preset is not None:
        lines += [scale_line(preset.for_env(env), env), ""]
    lines += ["**r_max**: ours, under the paper's protocol, and the paper's", ""]
    lines += paper_protocol_table(env, res, pp)
    lines += throttled_tables(env, res, keys=("r_sum",))
    return lines + verdicts(env, res, pp)


def verdicts(env: str, res, pp: dict[str, Any]) -> list[str]:
    """The paper's claim under our protocol and under its own, and InFuser
    against ACT where it ran."""
    lines = ["InFuser ahead of every baseline by more than one σ, ours:", ""]
    lines += claim(env, res) + [""]
    if pp:
        lines += ["The same under the paper's protocol:", ""]
        lines += claim(env, pp) + [""]
    if "act" in res and "infuser" in res:
        lines += [f"InFuser against {MODEL_NAMES['act']} (beyond the paper):", ""]
        lines += versus(res, "act") + [""]
    return lines


def opening(best: Mapping[str, str], reported: set[str], out: Path) -> list[str]:
    """The departures of every environment's best preset that has results."""
    lines = [
        "## Departures from the paper",
        "",
        "Each environment's best preset against the paper's scale (the `paper` "
        "preset), field by field; the file named beside each sets it, and its "
        "comments say what was measured. Beyond these, every figure in our "
        "columns is a final evaluation of the finished checkpoint on 100 held-out "
        "rollouts a seed, where the paper averages 15-rollout evaluations over a "
        "window of training (its column here: `infuser/report/paper_protocol.py`).",
        "",
    ]
    for env in ENVS:
        if env in best and best[env] in reported:
            lines += [f"**{TITLES[env]}**, `{best[env]}`:", ""]
            lines += departures(env, best[env], out) + [""]
    return lines
