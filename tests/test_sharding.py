"""Training split over 1, 2 and 4 devices (the ensemble on a seed axis, each
member's batch on a batch axis) gives the weights one device gives.

XLA fixes the CPU's device count when JAX starts, so each run is its own process
with `--xla_force_host_platform_device_count=4`.
"""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np

SCRIPT = textwrap.dedent(
    """
    import json, sys
    import jax
    import numpy as np
    from infuser.actions import ActionSpec
    from infuser.config import EncoderConfig, PolicyConfig
    from infuser.data import collect_episodes
    from infuser.envs import OscillatorConfig
    from infuser.train import TrainConfig, train

    devices, out = int(sys.argv[1]), sys.argv[2]
    assert jax.device_count() == 4, jax.devices()
    env = OscillatorConfig(image_size=8, N=3, max_steps=12)
    eps = collect_episodes("oscillator", env, 4)
    result = {}
    for memory in (0, 2):
      pc = PolicyConfig(
          model="infuser", image_shape=(8, 8, 3), sensor_dim=4, samples_per_step=3,
          action=ActionSpec(2), encoder=EncoderConfig(width=4, embed=8),
          fusion_width=8, fusion_out=8, decoder_width=8, memory=memory,
      )
      tc = TrainConfig(
          T=2, batch_size=8, seeds=2, max_steps=6, eval_every=3, min_lr=3e-3,
          constant_lr=True, devices=devices,
      )
      models = train(f"{out}/m{memory}", pc, tc, eps, progress=False)
      result[memory] = [np.asarray(a).tolist() for a in
                        jax.tree_util.tree_leaves(models) if hasattr(a, "shape")]
    print(json.dumps(result))
    """
)


def _weights(devices: int, tmp_path) -> dict[str, list[np.ndarray]]:
    """Weights after training without memory ("0") and with ("2")."""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4")
    env["JAX_PLATFORMS"] = "cpu"
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(devices), str(tmp_path)],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    return {k: [np.asarray(a) for a in v] for k, v in got.items()}


def test_training_on_two_and_four_devices_gives_one_devices_weights(tmp_path):
    one = _weights(1, tmp_path / "1")
    for devices in (2, 4):
        split = _weights(devices, tmp_path / str(devices))
        for memory in ("0", "2"):
            assert len(split[memory]) == len(one[memory])
            for a, b in zip(one[memory], split[memory], strict=True):
                np.testing.assert_allclose(a, b, rtol=2e-4, atol=2e-5)
            # The same losses along the way, and the loss moved: the steps trained.
            rows = [_losses(tmp_path / str(d) / f"m{memory}") for d in (1, devices)]
            np.testing.assert_allclose(rows[0], rows[1], rtol=2e-4)
            assert not np.allclose(rows[0][0], rows[0][-1], rtol=1e-3)


def _losses(run):
    lines = (run / "metrics.jsonl").read_text().splitlines()
    return np.asarray([json.loads(x)["train_loss"] for x in lines])
