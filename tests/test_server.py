"""The policy server and its client, as real processes on 127.0.0.1: lock-step
actions equal the evaluator's, bad messages are answered by field and change
nothing, and the faults a robot meets (a killed client, a killed and restarted
server, a missing token, many clients) end as documented."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from infuser.client import PolicyClient, ServerError
from infuser.deploy.protocol import pack, unpack

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parent.parent
CKPT = (
    ROOT
    / "results/experiments/checkpoints/bic-cpu-converged-b64/throttled/infuser/T2"
    / "checkpoint.ckpt"
)


def _serve(tmp: Path, *extra: str, port: int = 0) -> tuple[subprocess.Popen, int]:
    port_file = tmp / f"port-{time.monotonic_ns()}"
    cmd = [sys.executable, "-m", "infuser.cli", "serve", "--checkpoint", str(CKPT)]
    cmd += ["--port", str(port), "--port-file", str(port_file), *extra]
    # To a file: a pipe nobody reads would stall the server once it filled.
    log = port_file.with_suffix(".log")
    with log.open("wb") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 240
    while not port_file.exists():
        assert proc.poll() is None, log.read_text()
        assert time.monotonic() < deadline, "the server did not start"
        time.sleep(0.2)
    return proc, int(port_file.read_text())


def _stop(proc: subprocess.Popen) -> None:
    proc.kill()
    proc.wait(timeout=30)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    proc, port = _serve(tmp_path_factory.mktemp("serve"), "--max-connections", "9")
    yield f"ws://127.0.0.1:{port}"
    _stop(proc)


def _episode(client, seed, steps=None):
    """A lock-step BiC episode through the client; its actions."""
    from infuser.sim import envs

    info = client.policy
    env = envs.make("bic", **info["env_config"])
    obs, _ = env.reset(seed=seed)
    client.reset()
    out, k = [], 0
    while steps is None or k < steps:
        client.sensor(np.asarray(obs["x_t"]), obs["x"])
        if obs["image_new"]:
            client.image(float(obs["image_t"][0]), obs["image"])
        a = client.action(k * env.config.control_dt, sync=True)
        out.append(a.u)
        obs, _, term, trunc, _ = env.step(env.action_spec.for_env(a.u))
        k += 1
        if term or trunc:
            break
    return np.stack(out)


def test_lock_step_actions_are_the_evaluators(server):
    from infuser.sim import seeds as S
    from infuser.sim.evaluate import evaluate_checkpoint

    with PolicyClient(server, timeout_s=30) as client:
        got = [_episode(client, s) for s in S.seeds(S.CLI_EVAL, 2)]
        cfg = client.policy["env_config"]
    [(_, frames)] = evaluate_checkpoint(
        CKPT, "bic", cfg, S.seeds(S.CLI_EVAL, 2), members=[0], record=2
    )
    for a, f in zip(got, frames, strict=True):
        want = np.stack([step["action"] for step in f])
        np.testing.assert_allclose(a, want, rtol=1e-4, atol=3e-5)


def test_the_first_reply_describes_the_policy(server):
    with PolicyClient(server, timeout_s=30) as client:
        p = client.policy
    assert p["env"] == "bic" and p["T"] == 2 and p["sensor_dim"] == 4
    assert p["rates_hz"] == {"sensor": 500.0, "action": 50.0, "image": 25.0}
    assert len(p["checkpoint_sha256"]) == 64


def _raw(server):
    from websockets.sync.client import connect

    ws = connect(server, legacy=True)
    assert unpack(ws.recv())["type"] == "hello"
    return ws


def _ask(ws, message):
    """Send, and read the reply: a dict message carries an id, so even one the
    server takes is answered."""
    if isinstance(message, dict):
        message = {**message, "id": 7}
    ws.send(message if isinstance(message, bytes | str) else pack(message))
    return unpack(ws.recv(timeout=30))


@pytest.mark.parametrize(
    "message, field",
    [
        (b"\xc1\xff not msgpack", "message"),
        ("a text frame", "message"),
        (pack([1, 2]), "message"),
        ({"type": "dance"}, "type"),
        ({"type": "sensor", "t": 0.1}, "x"),
        ({"type": "sensor", "t": "soon", "x": np.zeros(4, np.float32)}, "t"),
        ({"type": "sensor", "t": 0.1, "x": np.zeros(5, np.float32)}, "x"),
        ({"type": "sensor", "t": 0.1, "x": np.full(4, np.nan, np.float32)}, "x"),
        (
            {
                "type": "sensor",
                "t": np.array([0.01, 0.005]),
                "x": np.zeros((2, 4), np.float32),
            },
            "t",
        ),
        (
            {"type": "image", "t": 0.1, "pixels": np.zeros((8, 8, 3), np.uint8)},
            "pixels",
        ),
        ({"type": "action", "t": float("nan")}, "t"),
        ({"type": "action", "t": 0.0}, "t"),
        (
            {
                "type": "sensor",
                "t": 0.1,
                "x": {"__nd__": True, "dtype": "object", "shape": [1], "data": b"x"},
            },
            "dtype",
        ),
        (
            {
                "type": "sensor",
                "t": 0.1,
                "x": {"__nd__": True, "dtype": "float32", "shape": [4], "data": b"abc"},
            },
            "data",
        ),
        (b"\x00" * (3 << 19), "message"),
    ],
)
def test_a_bad_message_is_answered_by_field_and_changes_nothing(server, message, field):
    clean, ws = _raw(server), _raw(server)
    try:
        before = []
        for w in (clean, ws):
            _ask(w, {"type": "sensor", "t": 0.0, "x": np.ones(4, np.float32)})
            _ask(
                w,
                {
                    "type": "image",
                    "t": 0.0,
                    "pixels": np.full((64, 64, 3), 90, np.uint8),
                },
            )
            before.append(_ask(w, {"type": "action", "t": 0.0, "sync": True})["u"])
        reply = _ask(ws, message)
        assert reply["type"] == "error" and reply["field"] == field, reply
        for w in (clean, ws):
            _ask(w, {"type": "sensor", "t": 0.02, "x": np.full(4, 0.5, np.float32)})
        a = _ask(clean, {"type": "action", "t": 0.02})
        b = _ask(ws, {"type": "action", "t": 0.02})
        np.testing.assert_array_equal(a["u"], b["u"])
        np.testing.assert_array_equal(before[0], before[1])
    finally:
        clean.close()
        ws.close()


def test_eight_clients_each_hold_their_own_state(server):
    from infuser.sim import seeds as S

    clients = [PolicyClient(server, timeout_s=30) for _ in range(8)]
    seeds = S.seeds(S.CLI_EVAL, 8)
    # Interleaved: every client's step k before any client's k + 1.
    from infuser.sim import envs

    cfg = clients[0].policy["env_config"]
    environments = [envs.make("bic", **cfg) for _ in clients]
    obs = [e.reset(seed=s)[0] for e, s in zip(environments, seeds, strict=True)]
    for c in clients:
        c.reset()
    got = [[] for _ in clients]
    for k in range(12):
        for i, (c, e) in enumerate(zip(clients, environments, strict=True)):
            c.sensor(np.asarray(obs[i]["x_t"]), obs[i]["x"])
            if obs[i]["image_new"]:
                c.image(float(obs[i]["image_t"][0]), obs[i]["image"])
            u = c.action(k * 0.02, sync=True).u
            got[i].append(u)
            obs[i] = e.step(e.action_spec.for_env(u))[0]
    for c in clients:
        c.close()
    with PolicyClient(server, timeout_s=30) as alone:
        for i, s in enumerate(seeds[:3]):
            np.testing.assert_allclose(
                np.stack(got[i]), _episode(alone, s, 12), atol=1e-6
            )


_KILLED_CLIENT = """
import sys, numpy as np
from infuser.client import PolicyClient
c = PolicyClient(sys.argv[1])
c.reset(); c.sensor(0.0, np.zeros(4)); c.image(0.0, np.zeros((64, 64, 3), np.uint8))
c.action(0.0, sync=True)
print("ready", flush=True)
sys.stdin.read()
"""


def test_a_killed_client_frees_its_connection(tmp_path):
    proc, port = _serve(tmp_path, "--max-connections", "1")
    url = f"ws://127.0.0.1:{port}"
    try:
        child = subprocess.Popen(
            [sys.executable, "-c", _KILLED_CLIENT, url],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
        )
        assert child.stdout.readline().strip() == b"ready"
        with pytest.raises(ConnectionRefusedError, match="HTTP 503"):
            PolicyClient(url, timeout_s=30)
        os.kill(child.pid, signal.SIGKILL)
        child.wait()
        child.stdin.close()
        child.stdout.close()
        deadline = time.monotonic() + 30
        while True:
            try:
                with PolicyClient(url, timeout_s=30) as c:
                    assert c.policy is not None
                break
            except ConnectionRefusedError:
                assert time.monotonic() < deadline, "the dead client's slot stayed"
                time.sleep(0.2)
    finally:
        _stop(proc)


def test_a_restarted_server_gets_the_safe_action_then_a_new_episode(tmp_path):
    proc, port = _serve(tmp_path)
    url = f"ws://127.0.0.1:{port}"
    client = PolicyClient(url, safe="hold", retry_s=0.2, timeout_s=5.0)
    try:
        client.reset()
        client.sensor(0.0, np.zeros(4))
        client.image(0.0, np.zeros((64, 64, 3), np.uint8))
        first = client.action(0.0, sync=True)
        assert not first.safe
        _stop(proc)
        gone = client.action(0.02)
        assert gone.safe and gone.note and np.array_equal(gone.u, first.u)
        proc, _ = _serve(tmp_path, port=port)
        deadline = time.monotonic() + 30
        while True:
            again = client.action(0.04)
            if client.connected:
                break
            assert time.monotonic() < deadline
            time.sleep(0.2)
        assert again.safe and "reset" in again.note
        client.reset()
        client.sensor(0.0, np.zeros(4))
        client.image(0.0, np.zeros((64, 64, 3), np.uint8))
        back = client.action(0.0, sync=True)
        assert not back.safe
        np.testing.assert_allclose(back.u, first.u, atol=1e-6)
    finally:
        client.close()
        _stop(proc)


def test_a_token_is_required_when_set(tmp_path):
    proc, port = _serve(tmp_path, "--token", "s3cret")
    url = f"ws://127.0.0.1:{port}"
    try:
        with pytest.raises(ConnectionRefusedError, match="HTTP 401"):
            PolicyClient(url, timeout_s=30)
        with pytest.raises(ConnectionRefusedError, match="HTTP 401"):
            PolicyClient(url, token="guess", timeout_s=30)
        with PolicyClient(url, token="s3cret", timeout_s=30) as c:
            assert c.policy["env"] == "bic"
    finally:
        _stop(proc)


def test_binding_beyond_loopback_needs_a_token():
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "infuser.cli",
            "serve",
            "--checkpoint",
            str(CKPT),
            "--host",
            "0.0.0.0",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2 and "--token" in out.stdout


def test_an_idle_connection_is_closed(tmp_path):
    proc, port = _serve(tmp_path, "--idle-timeout", "1")
    try:
        ws = _raw(f"ws://127.0.0.1:{port}")
        time.sleep(2.5)
        from websockets.exceptions import ConnectionClosed

        with pytest.raises(ConnectionClosed):
            ws.send(pack({"type": "reset"}))
            ws.recv(timeout=5)
    finally:
        _stop(proc)


def test_the_client_reports_a_refused_action(server):
    with PolicyClient(server, timeout_s=30) as client:
        client.reset()
        client.sensor(0.0, np.zeros(4))
        with pytest.raises(ServerError, match="before any image") as e:
            client.action(0.0)
        assert e.value.field == "t"
