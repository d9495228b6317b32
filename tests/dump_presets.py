"""Every named preset resolved for every environment, as JSON: the fixture
`tests/data/presets_daea5ec.json` that test_presets compares the preset files
with. It was written by this script run on commit daea5ec, before the presets
became files (`git worktree add W daea5ec`, then from W:
`PYTHONPATH=W python tests/dump_presets.py > tests/data/presets_daea5ec.json`)."""

import dataclasses
import importlib
import json

try:
    configs = importlib.import_module("infuser.experiment.configs")
    get_preset, names = configs.get_preset, configs.preset_names()
except ImportError:  # the flat layout, presets in code, before the files
    presets = importlib.import_module("infuser.presets")
    get_preset, names = presets.get_preset, sorted(presets.PRESETS)

ENVS = ("bic", "vbic", "cc", "oscillator")


def resolved(name: str) -> dict:
    p = get_preset(name)
    return {
        env: {
            "preset": dataclasses.asdict(p.for_env(env)),
            "env_config": dataclasses.asdict(p.env_config(env)),
            "protocol": dataclasses.asdict(p.env_protocol(env)),
            "variant": p.variant(env),
        }
        for env in ENVS
    }


if __name__ == "__main__":
    print(json.dumps({n: resolved(n) for n in sorted(names)}, indent=1, sort_keys=True))
