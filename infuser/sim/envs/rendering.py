"""Offscreen MuJoCo renderers set up for speed on a software GL."""

from __future__ import annotations

import mujoco


def make_renderer(model: mujoco.MjModel, size: int, hint: str = "") -> mujoco.Renderer:
    """A size x size renderer without shadows, reflections or skybox (together
    they cost about 5x the frame time at 64x64)."""
    try:
        renderer = mujoco.Renderer(model, size, size)
    except mujoco.FatalError as e:
        raise RuntimeError(
            f"Could not create a MuJoCo renderer ({e}). Headless rendering "
            f"needs MUJOCO_GL=egl set before mujoco is first imported{hint}."
        ) from e
    flags = renderer.scene.flags
    for flag in ("mjRND_SHADOW", "mjRND_REFLECTION", "mjRND_SKYBOX"):
        flags[getattr(mujoco.mjtRndFlag, flag)] = False
    return renderer
