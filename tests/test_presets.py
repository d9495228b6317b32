"""Presets as files: every name that existed before the presets became files
resolves to the same config (tests/data/presets_daea5ec.json, dumped from the
code of daea5ec by tests/dump_presets.py), and bad files or overrides are
refused with the field named."""

import json
from pathlib import Path

import pytest

from infuser.experiment.collection import field_defaults
from infuser.experiment.configs import CONFIGS, get_preset, preset_names
from tests.dump_presets import resolved

BEFORE = json.loads(
    (Path(__file__).parent / "data" / "presets_daea5ec.json").read_text()
)


def _json(x):
    return json.loads(json.dumps(x, sort_keys=True))


@pytest.mark.parametrize("name", sorted(BEFORE))
def test_every_old_name_resolves_to_the_same_config(name):
    # Fields added since daea5ec (ACT's) count at their defaults.
    before = {
        env: {**r, "preset": {**field_defaults(), **r["preset"]}}
        for env, r in BEFORE[name].items()
    }
    assert _json(resolved(name)) == before


def test_the_code_holds_a_handful_and_every_variant_is_a_commented_file():
    names = preset_names()
    assert names[:4] == ["paper", "cpu", "cpu-converged", "smoke"]
    assert set(BEFORE) <= set(names)
    for path in CONFIGS.glob("*.toml"):
        assert path.read_text().startswith("#"), f"{path.name} says why in a comment"


def test_the_best_recipes_are_aliases_that_keep_the_grid_directory():
    best = get_preset("vbic-best")
    assert best.name.endswith("-hidden-dagger1500") and best.memory == 128
    assert get_preset("bic-best").name == "cpu-converged-b64"


def test_set_changes_fields_merges_mappings_and_renames(tmp_path):
    p = get_preset(
        "cpu-converged",
        ["memory=16", "per_env.cc.solver=rk4", "max_seconds=none", "dart.vbic=0.1"],
    )
    assert (p.memory, p.max_seconds) == (16, None)
    assert p.per_env["cc"]["solver"] == "rk4"
    # The rest of CC's per_env and of dart is the base's, merged, not replaced.
    assert p.per_env["cc"]["max_seconds"] == 1380.0 and p.dart["cc"] == 0.2
    assert p.name.startswith("cpu-converged+") and "memory=16" in p.name
    assert get_preset("cpu-converged", ["anneal=0"]).anneal == 0.0


def test_a_file_outside_configs_names_its_base(tmp_path):
    f = tmp_path / "mine.toml"
    f.write_text(
        '# why\nbase = "cpu-converged"\nepisodes = 50\nmax_seconds = "none"\n'
        "[env_overrides.vbic]\nproprio_in_stream = true\n"
    )
    p = get_preset(str(f))
    assert get_preset("cpu-converged").max_seconds is not None
    assert (p.name, p.episodes, p.max_seconds) == ("mine", 50, None)
    assert p.env_config("vbic").proprio_in_stream


@pytest.mark.parametrize(
    "body, words",
    [
        ('base = "cpu"\nepisods = 5\n', "episods not a preset field"),
        ('base = "cpu"\nepisodes = "many"\n', "episodes takes int"),
        ('base = "cpu"\nmax_seconds = true\n', "max_seconds takes float or none"),
        ('base = "nope"\n', "Unknown experiment preset 'nope'"),
        ("episodes = 5\n", 'expected base = "NAME"'),
        ('base = "cpu"\nper_env = 3\n', "per_env takes a table"),
        ('base = "cpu"\n[per_env.cc]\nname = "x"\n', "per_env.cc.name"),
        ('base = "cpu"\nepisodes = \n', "not valid TOML"),
        ('alias = "cpu"\nepisodes = 3\n', "an alias file holds only"),
    ],
)
def test_a_bad_file_is_refused_with_the_field_named(tmp_path, body, words):
    f = tmp_path / "bad.toml"
    f.write_text(body)
    with pytest.raises(ValueError, match=words.replace("(", r"\(")):
        get_preset(str(f))


def test_files_that_refer_to_each_other_are_refused(tmp_path):
    (tmp_path / "a.toml").write_text(f'base = "{tmp_path / "b.toml"}"\n')
    (tmp_path / "b.toml").write_text(f'base = "{tmp_path / "a.toml"}"\n')
    with pytest.raises(ValueError, match="loop"):
        get_preset(str(tmp_path / "a.toml"))


@pytest.mark.parametrize(
    "override, words",
    [
        ("memory", "FIELD=VALUE"),
        ("memroy=3", "memroy not a preset field"),
        ("window=0", "window"),
        ("pool=2.5", "pool takes int"),
    ],
)
def test_a_bad_override_is_refused(override, words):
    with pytest.raises(ValueError, match=words):
        get_preset("cpu", [override])
