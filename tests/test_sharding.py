"""Training split over 4 devices (the ensemble on a seed axis, each member's
batch on a batch axis), and over two processes on this machine (jax.distributed,
CPU collectives over Gloo; the ensemble split over their 2 devices), gives the
weights one device gives.

XLA fixes the CPU's device count when JAX starts, so each run is its own process
with `--xla_force_host_platform_device_count=4`.
"""

import json
import os
import socket
import subprocess
import sys
import textwrap

import numpy as np
import pytest

# The slow tier (make test-slow): minutes of training or real processes.
pytestmark = pytest.mark.slow

ONE_PROCESS = """
import sys
import jax
devices, out = int(sys.argv[1]), sys.argv[2]
assert jax.device_count() == 4, jax.devices()
"""
# Each process sees one CPU device of its own; the run's mesh spans both.
TWO_PROCESSES = """
import sys
from infuser.learn.sharding import initialize
out, port, pid = sys.argv[2], sys.argv[3], int(sys.argv[4])
initialize(f"127.0.0.1:{port}", 2, pid)
import jax
assert jax.device_count() == 2 and jax.local_device_count() == 1, jax.devices()
devices = 2
"""
TRAIN = textwrap.dedent(
    """
    import json
    import numpy as np
    from infuser.core.actions import ActionSpec
    from infuser.core.config import EncoderConfig, PolicyConfig
    from infuser.sim.data import collect_episodes
    from infuser.sim.envs import OscillatorConfig
    from infuser import TrainConfig, train

    env = OscillatorConfig(image_size=8, N=3, max_steps=12)
    eps = collect_episodes("oscillator", env, 4)
    result = {}
    runs = {"0": (0, False, 0, "map"), "2": (2, False, 0, "map"),
            "2c": (2, True, 2, "gru")}
    for name, (memory, stored, chain, cell) in runs.items():
      pc = PolicyConfig(
          model="infuser", image_shape=(8, 8, 3), sensor_dim=4, samples_per_step=3,
          action=ActionSpec(2), encoder=EncoderConfig(width=4, embed=8),
          fusion_width=8, fusion_out=8, decoder_width=8, memory=memory,
          memory_cell=cell,
      )
      tc = TrainConfig(
          T=2, batch_size=8, seeds=2, max_steps=6, eval_every=3, min_lr=3e-3,
          constant_lr=True, devices=devices, stored_memory=stored, chain=chain,
      )
      models = train(f"{out}/m{name}", pc, tc, eps, progress=False)
      result[name] = [np.asarray(a).tolist() for a in
                        jax.tree_util.tree_leaves(models) if hasattr(a, "shape")]
    print(json.dumps(result))
    """
)


RUNS = ("0", "2", "2c")


def _parse(stdout: str) -> dict[str, list[np.ndarray]]:
    # The last JSON line: JAX's distributed runtime may log after it.
    line = [x for x in stdout.splitlines() if x.startswith("{")][-1]
    got = json.loads(line)
    return {k: [np.asarray(a) for a in v] for k, v in got.items()}


def _weights(devices: int, tmp_path) -> dict[str, list[np.ndarray]]:
    """Weights after training without memory ("0"), with ("2"), and on chains
    of stored memory made by a GRU cell ("2c"), which covers stored memory's
    gathering and scattering as well."""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4")
    env["JAX_PLATFORMS"] = "cpu"
    out = subprocess.run(
        [sys.executable, "-c", ONE_PROCESS + TRAIN, str(devices), str(tmp_path)],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    return _parse(out.stdout)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _two_process_weights(tmp_path) -> list[dict[str, list[np.ndarray]]]:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    port = str(_free_port())
    tmp_path.mkdir(parents=True)
    # Output to files, not pipes: a process blocked on a full pipe would miss the
    # other's shutdown barrier.
    logs = [tmp_path / f"process{pid}.out" for pid in (0, 1)]
    procs = []
    for pid, log in enumerate(logs):
        with log.open("w") as f:
            procs.append(
                subprocess.Popen(
                    [sys.executable, "-c", TWO_PROCESSES + TRAIN, "2", str(tmp_path)]
                    + [port, str(pid)],
                    env=env,
                    stdout=f,
                    stderr=subprocess.STDOUT,
                    text=True,
                )
            )
    try:
        codes = [p.wait(timeout=600) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    texts = [log.read_text() for log in logs]
    assert codes == [0, 0], [t[-3000:] for t in texts]
    return [_parse(t) for t in texts]


@pytest.fixture(scope="module")
def one_device(tmp_path_factory):
    """The reference: the run on one device, its weights and its directory."""
    out = tmp_path_factory.mktemp("one")
    return _weights(1, out), out


def test_training_on_four_devices_gives_one_devices_weights(tmp_path, one_device):
    one, one_dir = one_device
    # No 2-device case: its mesh is the one the two processes below make.
    split = _weights(4, tmp_path)
    for memory in RUNS:
        assert len(split[memory]) == len(one[memory])
        for a, b in zip(one[memory], split[memory], strict=True):
            np.testing.assert_allclose(a, b, rtol=2e-4, atol=2e-5)
        # The same losses along the way, and the loss moved: the steps trained.
        rows = [_losses(d / f"m{memory}") for d in (one_dir, tmp_path)]
        np.testing.assert_allclose(rows[0], rows[1], rtol=2e-4)
        assert not np.allclose(rows[0][0], rows[0][-1], rtol=1e-3)


def _losses(run):
    lines = (run / "metrics.jsonl").read_text().splitlines()
    return np.asarray([json.loads(x)["train_loss"] for x in lines])


def test_training_over_two_processes_gives_one_processes_weights(tmp_path, one_device):
    one, one_dir = one_device
    both = _two_process_weights(tmp_path / "two")
    for memory in RUNS:
        for got in both:  # each process ends with the whole ensemble
            assert len(got[memory]) == len(one[memory])
            for a, b in zip(one[memory], got[memory], strict=True):
                np.testing.assert_allclose(a, b, rtol=2e-4, atol=2e-5)
        rows = [_losses(d / f"m{memory}") for d in (one_dir, tmp_path / "two")]
        np.testing.assert_allclose(rows[0], rows[1], rtol=2e-4)
