"""A batch of environments stepped in lockstep, in this process or spread over
worker processes.

A closed-loop evaluation spends most of its time in the environments: MuJoCo's
physics and, above all, its software-GL rendering, one environment after
another on one core. A pool of `workers` processes steps its share of the batch
on each core while the policy waits, so an evaluation scales with the cores the
machine has. Each worker builds its environments from the same picklable
`make_env` and steps them with the same actions, so its rollouts are the ones
this process would step, bit for bit.

The workers are this package's own processes, started with this interpreter;
they import MuJoCo and the environments, never JAX. Messages between them are
pickled over the pipes the pool opens for them: nothing else reaches them.
"""

from __future__ import annotations

import collections
import os
import pickle
import signal
import subprocess
import sys
from collections.abc import Callable, Mapping
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from infuser.sim.envs.multirate import PhysicsError

Step = tuple[Any, float, bool, bool, dict[str, Any]]


def guarded_step(
    env: Any, action: np.ndarray, k: int
) -> tuple[Step | None, str | None]:
    """`env.step(action)`'s five results, or None and why the environment failed
    at step `k`: an unstable simulation, or a non-finite observation or reward."""
    try:
        o, r, term, trunc, info = env.step(action)
    except PhysicsError as e:
        return None, f"step {k}: {e}"
    if not (np.isfinite(r) and np.all(np.isfinite(o["x"]))):
        return None, f"step {k}: non-finite observation or reward"
    return (o, r, term, trunc, info), None


# A worker's messages and start-up (about a second: MuJoCo and a GL context) pay
# off only over a share of several environments.
MIN_SHARE = 8


def default_workers(n: int) -> int:
    """Workers for `n` environments: one per core this process may run on, each
    with at least MIN_SHARE environments; none on a single core, where a worker
    would only add its messages to the same core's work."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1
    return min(cores, n // MIN_SHARE) if cores > 1 else 0


class EnvPool:
    """`n` environments from `make_env`, stepped here (`workers` 0) or dealt out
    over `workers` processes (None: `default_workers(n)`), environment i to
    worker i mod `workers`, so that any slice of them keeps every worker busy.

    `submit_reset({i: seed})` and `submit_step({i: action}, k)` send their work
    and return at once; `collect()` waits for the oldest work submitted and
    returns what each environment it named gave back (`reset`'s observation,
    `guarded_step`'s result). So the caller can prepare one batch's actions
    while the workers step another. `reset(seeds)` and `step(actions, k)` do
    both. Use it as a context manager, or `close()` it: the workers end with it.
    """

    def __init__(self, make_env: Callable[[], Any], n: int, workers: int | None = 0):
        if workers is None:
            workers = default_workers(n)
        if workers < 0:
            raise ValueError(f"workers must be >= 0; got {workers}.")
        self.n = n
        self._w = workers = min(workers, n)
        self._local: list[Any] = [] if workers else [make_env() for _ in range(n)]
        self._pending: collections.deque[Any] = collections.deque()
        self._workers: list[_Worker] = []
        if workers:
            try:
                blob = pickle.dumps(make_env)
            except (pickle.PicklingError, AttributeError, TypeError) as e:
                raise ValueError(
                    "Environments built in worker processes need a picklable "
                    "make_env, such as functools.partial(infuser.sim.envs.make, "
                    f"name, **config); got {make_env!r} ({e})."
                ) from None
            try:
                for w in range(workers):
                    self._workers.append(_Worker(blob, len(range(w, n, workers))))
            except BaseException:
                self.close()
                raise

    def submit_reset(self, seeds: Mapping[int, int]) -> None:
        self._submit("reset", seeds)

    def submit_step(self, actions: Mapping[int, np.ndarray], k: int) -> None:
        self._submit("step", actions, k)

    def _submit(self, kind: str, work: Mapping[int, Any], k: int = 0) -> None:
        bad = [i for i in work if not 0 <= i < self.n]
        if bad:
            raise ValueError(f"{self.n} environments (0 to {self.n - 1}); got {bad}.")
        if not self._workers:
            done = {
                i: self._local[i].reset(seed=v)[0]
                if kind == "reset"
                else guarded_step(self._local[i], v, k)
                for i, v in work.items()
            }
            self._pending.append(done)
            return
        W, busy = self._w, []
        for w, worker in enumerate(self._workers):
            mine = {i // W: v for i, v in work.items() if i % W == w}
            if mine:
                worker.send((kind, k, mine))
                busy.append(w)
        self._pending.append(busy)

    def collect(self) -> dict[int, Any]:
        if not self._pending:
            raise RuntimeError("collect() with no work submitted.")
        head = self._pending.popleft()
        if not self._workers:
            return head
        W = self._w
        return {
            j * W + w: out
            for w in head
            for j, out in self._workers[w].receive().items()
        }

    def reset(self, seeds: list[int]) -> list[Mapping[str, Any]]:
        if len(seeds) != self.n:
            raise ValueError(f"{self.n} environments, but {len(seeds)} seeds.")
        self.submit_reset(dict(enumerate(seeds)))
        got = self.collect()
        return [got[i] for i in range(self.n)]

    def step(
        self, actions: Mapping[int, np.ndarray], k: int
    ) -> dict[int, tuple[Step | None, str | None]]:
        self.submit_step(actions, k)
        return self.collect()

    def close(self) -> None:
        for w in self._workers:
            w.close()
        self._workers = []
        self._pending.clear()

    def __enter__(self) -> EnvPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _Worker:
    """One worker process and its two pipes."""

    def __init__(self, make_env: bytes, n: int):
        down_r, down_w = os.pipe()
        up_r, up_w = os.pipe()
        try:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "infuser.sim.env_pool", str(down_r), str(up_w)],
                pass_fds=(down_r, up_w),
            )
        finally:
            os.close(down_r)
            os.close(up_w)
        self._out = Connection(down_w, readable=False)
        self._in = Connection(up_r, writable=False)
        try:
            self.send(("build", make_env, n))
            self.receive()
        except BaseException:
            self.close()
            raise

    def send(self, msg: tuple[Any, ...]) -> None:
        try:
            self._out.send(msg)
        except OSError:
            self._died()

    def receive(self) -> Any:
        try:
            kind, value = self._in.recv()
        except (EOFError, OSError):
            self._died()
        if kind == "error":
            raise RuntimeError(f"An environment worker failed: {value}")
        return value

    def _died(self) -> None:
        code = self.proc.wait(timeout=10)
        raise RuntimeError(
            f"An environment worker (pid {self.proc.pid}) ended with exit status "
            f"{code} mid-evaluation; its output above says why."
        )

    def close(self) -> None:
        for conn in (self._out, self._in):
            conn.close()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def _serve(down: Connection, up: Connection) -> None:
    envs: list[Any] = []
    while True:
        try:
            msg = down.recv()
        except EOFError:  # the pool closed, or its process ended
            return
        try:
            if msg[0] == "build":
                make_env = pickle.loads(msg[1])
                envs = [make_env() for _ in range(msg[2])]
                out: Any = None
            elif msg[0] == "reset":
                out = {i: envs[i].reset(seed=s)[0] for i, s in msg[2].items()}
            else:
                k, actions = msg[1], msg[2]
                out = {i: guarded_step(envs[i], a, k) for i, a in actions.items()}
        except Exception as e:  # reported to the pool, which raises it
            reply: tuple[str, Any] = ("error", f"{type(e).__name__}: {e}")
        else:
            reply = ("ok", out)
        try:
            up.send(reply)
        except OSError:  # the pool's process ended without closing the pipes
            return


if __name__ == "__main__":
    # A Ctrl-C reaches the whole process group; the pool ends its workers itself.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _serve(
        Connection(int(sys.argv[1]), writable=False),
        Connection(int(sys.argv[2]), readable=False),
    )
