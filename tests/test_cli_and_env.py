import importlib.util
import json

import numpy as np
import pytest

from infuser.cli import main
from infuser.sim import envs
from infuser.sim.evaluate import expert_rollouts


def test_oscillator_expert_reaches_the_goal():
    env = envs.make("oscillator")
    rolls = expert_rollouts(lambda: env, env.expert, list(range(10)))
    assert all(r.reward_max > -0.02 for r in rolls)


def test_registry_lists_names():
    with pytest.raises(ValueError, match="Unknown environment 'cheetah'; registered: "):
        envs.make("cheetah")
    assert {"bic", "vbic", "oscillator"} <= set(envs.names())


@pytest.mark.slow
def test_cli_train_and_eval(tmp_path, capsys):
    run = tmp_path / "run"
    code = main(
        [
            "train",
            "--episodes",
            "6",
            "--steps",
            "4",
            "--seeds",
            "2",
            "--batch-size",
            "16",
            "--eval-every",
            "2",
            "--memory",
            "2",
            "--out",
            str(run),
        ]
    )
    assert code == 0
    assert (run / "checkpoint.ckpt").is_file() and (run / "config.json").is_file()
    code = main(
        [
            "eval",
            "--checkpoint",
            str(run / "checkpoint.ckpt"),
            "--T",
            "4",
            "--p-drop",
            "0.2",
            "--drop-mode",
            "continue",
            "--rollouts",
            "2",
            "--video",
            "1",
            "--option",
            "max_steps=20",
        ]
    )
    assert code == 0
    result = json.loads((run / "eval.json").read_text())
    assert len(result["members"]) == 2 and result["T"] == 4
    assert [r["steps"] for r in result["members"][0]["per_rollout"]] == [20, 20]
    assert (run / "rollouts.gif").stat().st_size > 1000
    capsys.readouterr()
    out = tmp_path / "memory.json"
    args = ["diagnose", "memory", "--env", "oscillator", "--option", "max_steps=20"]
    args += ["--checkpoint", str(run / "checkpoint.ckpt"), "--rollouts", "5"]
    assert main([*args, "--members", "1", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert [m["member"] for m in result["members"]] == [1]
    row = result["members"][0]
    assert row["with_memory"]["rollouts"] == row["forgotten"]["rollouts"] == 5
    assert row["probe"] == [] and row["success_by_hidden"] == {}  # none hidden
    assert len(row["r_max_per_episode"]) == len(result["seeds"]) == 5
    printed = " ".join(capsys.readouterr().out.split())
    assert "with every interval's memory empty" in printed
    assert main([*args, "--members", "2"]) == 2
    assert "indices into the checkpoint's 2 members" in capsys.readouterr().out
    assert main([*args, "--bins", "6"]) == 2
    assert "--bins must be between 1 and --rollouts (5); got 6" in " ".join(
        capsys.readouterr().out.split()
    )
    (tmp_path / "junk.ckpt").write_bytes(b"junk")
    with pytest.raises(SystemExit, match="not an infuser checkpoint"):
        main(["eval", "--checkpoint", str(tmp_path / "junk.ckpt")])


@pytest.mark.slow
def test_demo_runs_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    code = main(
        [
            "demo",
            "--env",
            "oscillator",
            "--out",
            str(out),
            "--episodes",
            "6",
            "--steps",
            "3",
            "--finetune-steps",
            "2",
            "--seeds",
            "1",
            "--rollouts",
            "2",
        ]
    )
    assert code == 0
    result = json.loads((out / "demo.json").read_text())
    assert set(result["eval"]) == {"2", "4"}
    # The T=4 figure is of the model fine-tuned at T=4, not the T=2 one.
    assert result["finetune_T4"]["step"] == 2
    t4 = json.loads((out / "eval_T4" / "eval.json").read_text())
    assert t4["checkpoint"].endswith("finetune_T4/checkpoint.ckpt")
    assert (out / "eval_T2" / "rollouts.gif").is_file()
    args = ["diagnose", "memory", "--env", "oscillator", "--checkpoint"]
    assert main([*args, t4["checkpoint"]]) == 2
    assert "has no memory across intervals" in capsys.readouterr().out


def test_expert_eval_writes_its_figures(tmp_path, capsys):
    from infuser.cli import main

    out = tmp_path / "expert.json"
    assert (
        main(
            [
                "expert",
                "eval",
                "--env",
                "oscillator",
                "--episodes",
                "3",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    got = json.loads(out.read_text())
    assert got["env"] == "oscillator" and got["rollouts"] == 3
    assert 0.0 <= got["success"] <= 1.0
    assert f"success {got['success']:.3f}" in capsys.readouterr().out


def test_environments_and_datasets_import_without_jax():
    import subprocess
    import sys

    code = (
        "import sys, infuser, infuser.sim.envs, infuser.sim.data, infuser.sim.experts; "
        "loaded = [m for m in ('jax', 'equinox', 'diffrax') if m in sys.modules]; "
        "assert not loaded, loaded; "
        "assert infuser.ActionSpec is infuser.sim.envs.action_spec('bic').__class__"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr


@pytest.mark.skipif(
    importlib.util.find_spec("lerobot") is not None, reason="lerobot is installed"
)
def test_lerobot_commands_without_the_extra_say_how_to_get_it(tmp_path):
    with pytest.raises(SystemExit, match="make lerobot"):
        main(["export", "lerobot", "--data", str(tmp_path), "--out", str(tmp_path)])


def test_collect_sets_the_environment_options_it_is_given(tmp_path, capsys):
    from infuser.sim.data import load_episodes

    out = tmp_path / "vbic"
    args = ["collect", "--env", "vbic", "--episodes", "1", "--workers", "1"]
    main([*args, "--out", str(out), "--option", "proprio_in_stream=true"])
    (ep,) = load_episodes(out)
    # Force-torque (3) then the cup's position and velocity (4).
    assert ep.sensor_values().shape[1] == 7
    meta = json.loads((out / "zarr.json").read_text())["attributes"]
    assert meta["env_config"]["proprio_in_stream"] is True
    for bad, says in [
        ("proprio=true", "NAME a field of BallInCupConfig"),
        ("proprio_in_stream", "NAME=VALUE"),
        ("proprio_in_stream=yes", "takes true or false"),
        ("max_steps=ten", "takes int values"),
    ]:
        capsys.readouterr()
        assert main([*args, "--out", str(tmp_path / "x"), "--option", bad]) == 2
        assert says in " ".join(capsys.readouterr().out.split())
    bic = ["collect", "--env", "bic", "--out", str(tmp_path / "y")]
    assert main([*bic, "--option", "proprio_in_stream=true"]) == 2
    assert "BiC's stream is already" in " ".join(capsys.readouterr().out.split())
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_collect_with_a_named_expert_records_its_actions(tmp_path, capsys):
    from infuser.sim.data import load_episodes
    from infuser.sim.data.collect import episode_seed
    from infuser.sim.experts import load_expert

    out = tmp_path / "blind"
    args = ["collect", "--env", "vbic", "--episodes", "1", "--workers", "1"]
    main([*args, "--out", str(out), "--expert", "vbic-blind"])
    meta = json.loads((out / "zarr.json").read_text())["attributes"]
    assert meta["expert"] == "vbic-blind"
    (ep,) = load_episodes(out)
    # The first recorded action is the blind expert's at the episode's start, which
    # the privileged expert (it sees this episode's mass and length) would not take.
    _, info = envs.make("vbic").reset(seed=episode_seed(0, 0))
    first = ep.actions.values[0]
    np.testing.assert_allclose(first, load_expert("vbic-blind")(info), atol=1e-6)
    assert not np.allclose(first, load_expert("vbic")(info), atol=1e-4)
    capsys.readouterr()
    assert main([*args, "--out", str(tmp_path / "x"), "--expert", "bic"]) == 2
    assert "'bic' is not an expert for 'vbic'" in capsys.readouterr().out
    assert not (tmp_path / "x").exists()
