"""What BiC's frames cost at MuJoCo's mesh qualities, and how many pixels move.

`python -m benchmarks.render_quality [--episodes 6]`

A grid's final evaluation spends about half its time rendering
(`benchmarks.eval_split`). The frame's cost on a software GL follows the number
of vertices of the built-in meshes (`model.vis.quality`: slices and stacks of
the ball, the cup's capsules and the string's segments, quads of the floor), so
a coarser mesh renders faster; but a changed pixel changes what the policy sees,
and every grid row would have to be re-run. This renders the same states at
each quality (random actions from the episodes' resets) and prints the time per
frame and the pixels that differ from today's frames, at the rendered size and
after the encoder's 2x pooling.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from infuser.core.nn import pool_images  # noqa: E402
from infuser.sim.envs import ball_in_cup, make  # noqa: E402
from infuser.sim.envs.rendering import make_renderer  # noqa: E402

TODAY = (28, 16, 4)  # MuJoCo's defaults, which every grid so far rendered with
QUALITIES = (TODAY, (20, 12, 4), (16, 8, 4), (12, 8, 4), (8, 4, 4), (6, 3, 1))


def _renderer(slices: int, stacks: int, quads: int) -> mujoco.Renderer:
    model = ball_in_cup._template_model()
    q = model.vis.quality
    before = (q.numslices, q.numstacks, q.numquads)
    # The GL context builds its meshes from the model when it is made.
    q.numslices, q.numstacks, q.numquads = slices, stacks, quads
    try:
        return make_renderer(model, 64)
    finally:
        q.numslices, q.numstacks, q.numquads = before


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=6)
    a = ap.parse_args()
    env = make("bic")
    option = mujoco.MjvOption()
    renderers = {q: _renderer(*q) for q in QUALITIES}
    spent = dict.fromkeys(QUALITIES, 0.0)
    moved = dict.fromkeys(QUALITIES, 0)
    moved_pooled = dict.fromkeys(QUALITIES, 0)
    frames = 0
    rng = np.random.default_rng(0)
    for ep in range(a.episodes):
        env.reset(seed=ep)
        done = False
        while not done:
            u = rng.uniform(-1, 1, env.action_spec.dim).astype(np.float32)
            _, _, term, trunc, _ = env.step(env.action_spec.for_env(u))
            done = term or trunc
            images = {}
            for q, r in renderers.items():
                start = time.perf_counter()
                mujoco.mjv_updateScene(
                    env.model,
                    env.data,
                    option,
                    None,
                    env._camera,
                    mujoco.mjtCatBit.mjCAT_ALL.value,
                    r.scene,
                )
                images[q] = r.render().copy()
                spent[q] += time.perf_counter() - start
            today = images[TODAY]
            for q, img in images.items():
                moved[q] += int((img != today).any(axis=-1).sum())
                pooled = pool_images(img, 2) != pool_images(today, 2)
                moved_pooled[q] += int(pooled.any(axis=-1).sum())
            frames += 1
    print(f"{frames} frames of {a.episodes} BiC episodes, 64x64")
    print("slices/stacks/quads   us/frame   pixels moved/frame   at 32 px pooled")
    for q in QUALITIES:
        print(
            f"  {q[0]:3d}/{q[1]:3d}/{q[2]:2d}{' (today)' if q == TODAY else '        '}"
            f" {1e6 * spent[q] / frames:9.0f} {moved[q] / frames:17.1f}"
            f" {moved_pooled[q] / frames:18.1f}"
        )


if __name__ == "__main__":
    main()
