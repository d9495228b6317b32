"""The policy server end to end through the client, on loopback.

`python -m benchmarks.server_latency [--actions 100000] [--soak 1000000]`

Paced: BiC's real rates against the wall clock (500 Hz samples, each its own
message; 50 Hz actions; a 64 px image every 2 control steps, stamped when taken),
the action round trip measured from its request to its reply, apart for the
actions asked right after an image (whose embedding runs beside them), with
deadline misses (a reply after the next control tick), a histogram, and the CPU
time both processes used. Soak: messages flat out (samples, images and actions
in the paced mix), the server's resident memory and the action latency over the
first and the last tenth.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from infuser.client import PolicyClient

ROOT = Path(__file__).resolve().parent.parent
CKPT = (
    ROOT
    / "results/experiments/checkpoints/bic-cpu-converged-b64/throttled/infuser/T2"
    / "checkpoint.ckpt"
)


def _serve(tmp: Path) -> tuple[subprocess.Popen, int]:
    port_file = tmp / "port"
    log = (tmp / "serve.log").open("wb")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "infuser.cli",
            "serve",
            "--checkpoint",
            str(CKPT),
            "--port",
            "0",
            "--port-file",
            str(port_file),
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    while not port_file.exists():
        if proc.poll() is not None:
            raise SystemExit((tmp / "serve.log").read_text())
        time.sleep(0.2)
    return proc, int(port_file.read_text())


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _loop(client: PolicyClient, actions: int, paced: bool, rng: np.random.Generator):
    dt, N, T = 0.02, 10, 2
    image = rng.integers(0, 256, (64, 64, 3), np.uint8)
    lat, at_image, order, misses = [], [], [], 0
    client.reset()
    client.sensor(0.0, rng.normal(size=4).astype(np.float32))
    start = time.perf_counter()
    for k in range(actions):
        t = k * dt
        if k:
            for i in range(1, N + 1):
                ts = (k - 1) * dt + i * dt / N
                if paced:
                    _until(start + ts)
                client.sensor(ts, rng.normal(size=4).astype(np.float32))
        new = k % T == 0
        if new:
            client.image(t, image)
        t0 = time.perf_counter()
        a = client.action(t, sync=k == 0)
        took = time.perf_counter() - t0
        if a.safe:
            raise SystemExit(f"the server stopped answering at action {k}: {a.note}")
        (at_image if new else lat).append(took)
        order.append(took)
        if paced and time.perf_counter() > start + t + dt:
            misses += 1
    ms = [np.asarray(v) * 1e3 for v in (lat, at_image, order)]
    return ms[0], ms[1], ms[2], misses


def _until(deadline: float) -> None:
    left = deadline - time.perf_counter()
    if left > 2e-3:
        time.sleep(left - 1e-3)
    while time.perf_counter() < deadline:
        pass


def _row(name: str, ms: np.ndarray) -> str:
    p = np.percentile(ms, [50, 99])
    return (
        f"{name:28s} n={len(ms):7d}  p50 {p[0]:.3f} ms  p99 {p[1]:.3f} ms  "
        f"max {ms.max():.3f} ms"
    )


def _histogram(ms: np.ndarray) -> str:
    edges = [0, 0.1, 0.2, 0.3, 0.5, 1, 2, 5, 10, np.inf]
    counts, _ = np.histogram(ms, edges)
    out = []
    for lo, hi, c in zip(edges[:-1], edges[1:], counts, strict=True):
        bar = "#" * int(round(50 * c / max(counts.max(), 1)))
        out.append(f"  [{lo:5.1f}, {hi:5.1f}) ms {c:8d} {bar}")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--actions", type=int, default=100_000, help="paced actions")
    ap.add_argument("--soak", type=int, default=0, help="messages flat out")
    a = ap.parse_args()
    cpu = platform.processor() or platform.machine()
    model = next(
        (
            line.split(":", 1)[1].strip()
            for line in Path("/proc/cpuinfo").read_text().splitlines()
            if line.startswith("model name")
        ),
        cpu,
    )
    print(f"CPU: {model}, {os.cpu_count()} cores")
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        proc, port = _serve(Path(tmp))
        try:
            client = PolicyClient(f"ws://127.0.0.1:{port}", timeout_s=10)
            _loop(client, 50, False, rng)  # every program compiled
            if a.actions:
                s0, c0 = _cpu_s(proc.pid), resource.getrusage(resource.RUSAGE_SELF)
                w0 = time.perf_counter()
                lat, img, _, misses = _loop(client, a.actions, True, rng)
                wall = time.perf_counter() - w0
                s1, c1 = _cpu_s(proc.pid), resource.getrusage(resource.RUSAGE_SELF)
                both = np.concatenate([lat, img])
                print(f"paced at BiC's rates: {a.actions} actions in {wall:.1f} s")
                print(_row("every action", both))
                print(_row("actions at image arrivals", img))
                print(_row("the others", lat))
                print(f"deadline misses at 50 Hz: {misses}")
                client_cpu = (c1.ru_utime + c1.ru_stime) - (c0.ru_utime + c0.ru_stime)
                print(
                    f"CPU use: server {100 * (s1 - s0) / wall:.1f}% of a core, "
                    f"client {100 * client_cpu / wall:.1f}%"
                )
                print("histogram of every action's round trip:")
                print(_histogram(both))
            if a.soak:
                # A control step is N samples, an image every other step, and an
                # action: 11.5 messages.
                steps = int(a.soak / 11.5)
                rss0 = _rss_mb(proc.pid)
                w0 = time.perf_counter()
                _, _, order, _ = _loop(client, steps, False, rng)
                wall = time.perf_counter() - w0
                rss1 = _rss_mb(proc.pid)
                tenth = len(order) // 10
                messages = int(steps * 11.5)
                rate = messages / wall
                print(f"soak: {messages} messages in {wall:.1f} s ({rate:.0f}/s)")
                print(f"server RSS {rss0:.1f} MB -> {rss1:.1f} MB")
                print(_row("first tenth", order[:tenth]))
                print(_row("last tenth", order[-tenth:]))
            client.close()
        finally:
            proc.kill()
            proc.wait()


if __name__ == "__main__":
    main()
