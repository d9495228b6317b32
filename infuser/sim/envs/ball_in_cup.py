"""Ball-in-Cup (BiC) and variable Ball-in-Cup (vBiC) as multi-rate environments.

Physics is the DeepMind Control Suite model: a planar cup on two slide joints and a
ball on a string tendon of maximum length 0.3 m, physics step 2 ms, control step
20 ms, so N = 10 high-rate samples per control step.

- BiC: the high-rate sample is the cup's position and velocity (n = 4).
- vBiC: ball mass and string length drawn within +-1/3 of nominal at every reset;
  the high-rate sample is a force-torque reading at the cup mount (planar force x,
  z and torque about y, n = 3).

Reward 1 while the ball is in the cup (the suite's target test), else -0.05; an
episode terminates after 5 consecutive in-cup steps. Images come from a fixed camera
framing the reachable workspace every T control steps, each dropped with
probability p_drop. Privileged state lives in `info`, never in the observation.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
from typing import Any, ClassVar

import mujoco
import numpy as np

from infuser.core.actions import ActionSpec
from infuser.sim.envs.multirate import (
    MultiRateConfig,
    MultiRateEnv,
    check_stable,
    instabilities,
)
from infuser.sim.envs.rendering import make_renderer

NOMINAL_STRING = 0.3
IN_CUP_TO_FINISH = 5


@dataclasses.dataclass(frozen=True)
class BallInCupConfig(MultiRateConfig):
    variable: bool = False
    N: int = 10
    # Append the commanded action (the last one sent, 2 channels) to each high-rate
    # sample: what any real controller knows. vBiC's force-torque reading alone
    # holds no velocity, and every interval restarts from one image.
    action_in_stream: bool = False
    # vBiC: append the cup's position and velocity (4 channels, after the
    # force-torque reading) to each sample, as a real arm's joint encoders give
    # them at the sensor's rate. BiC's stream is already exactly that.
    proprio_in_stream: bool = False
    # A diagnostic, not what a robot senses: append the ball's position and
    # velocity (4 channels, before the action when that is streamed too) to each
    # sample, so that a policy need not read the ball from the image. How far
    # that lifts a policy splits what perception costs it from what memory does.
    ball_in_stream: bool = False
    OBSERVED: ClassVar[tuple[str, ...]] = (
        *MultiRateConfig.OBSERVED,
        "variable",
        "N",
        "action_in_stream",
        "proprio_in_stream",
        "ball_in_stream",
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.proprio_in_stream and not self.variable:
            raise ValueError(
                "proprio_in_stream adds the cup's position and velocity to vBiC's "
                "force-torque stream; BiC's stream is already the cup's position "
                "and velocity."
            )
        if self.N != 10:
            raise ValueError(
                f"Ball-in-Cup samples at every 2 ms physics step of a 20 ms control "
                f"step, so N must be 10, got {self.N}."
            )

    @property
    def control_dt(self) -> float:
        return 0.02

    @property
    def samples_per_step(self) -> int:
        return self.N


def _pair(a: int, b: int) -> slice:
    if b != a + 1:
        raise RuntimeError(f"Expected adjacent joint addresses, got {a} and {b}.")
    return slice(a, a + 2)


def _model_xml() -> tuple[str, dict[str, bytes]]:
    from dm_control.suite import ball_in_cup

    xml, assets = ball_in_cup.get_model_and_assets()
    xml = xml.decode() if isinstance(xml, bytes) else xml
    # A camera looking along +y at the workspace's centre, wide enough for the cup's
    # travel plus the string; a site at the cup's mount for the force-torque sensor.
    xml = xml.replace(
        '<camera name="cam1"',
        '<camera name="fixed" pos="0 -1.6 0.55" xyaxes="1 0 0 0 0 1" fovy="38"/>\n'
        '    <camera name="cam1"',
    )
    xml = xml.replace(
        '<site name="cup" pos="0 0 -.108" size=".005"/>',
        '<site name="cup" pos="0 0 -.108" size=".005"/>\n'
        '      <site name="mount" pos="0 0 0" size=".005" group="4"/>',
    )
    xml = xml.replace(
        "</mujoco>",
        '  <sensor>\n    <force name="mount_force" site="mount"/>\n'
        '    <torque name="mount_torque" site="mount"/>\n  </sensor>\n</mujoco>',
    )
    return xml, assets


@functools.cache
def _template_model() -> mujoco.MjModel:
    model = mujoco.MjModel.from_xml_string(*_model_xml())
    # No multisample anti-aliasing: on a software GL it triples the render time of a
    # 64x64 frame, for edges one pixel softer.
    model.vis.quality.offsamples = 0
    return model


def _make_renderer(model: mujoco.MjModel, size: int) -> mujoco.Renderer:
    return make_renderer(model, size, ", or pass render=False")


@functools.cache
def _shared_renderer(size: int) -> mujoco.Renderer:
    """One renderer per process and image size for every BiC and vBiC environment.
    Making one (a GL context, the model's textures) takes about 0.2 s, more than
    an episode's frames. A vBiC environment with a renderer of its own took about
    75 MB, 12 MB without: 7.5 GB for an evaluation's 100 environments in lockstep,
    which the process kept for its next grid cell. A vBiC model differs
    from the template only in the ball's mass and the string's length; the GL
    context holds the textures and meshes, alike for all, and the scene is built
    from each environment's own model (`_draw`), so its string is its own."""
    return _make_renderer(_template_model(), size)


# Never changed: the renderer's own default options.
_SCENE_OPTION = mujoco.MjvOption()


class BallInCupEnv(MultiRateEnv):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}
    action_spec = ActionSpec(continuous=2)
    config: BallInCupConfig

    def __init__(self, config: BallInCupConfig = BallInCupConfig()):
        sensors = (3 + 4 * config.proprio_in_stream) if config.variable else 4
        sensors += 4 * config.ball_in_stream
        super().__init__(config, sensors + 2 * config.action_in_stream)
        # vBiC changes mass and string length per reset, so it owns a copy; BiC only
        # reads the model and shares one (a copy carries ~10 MB of textures).
        template = _template_model()
        self.model = copy.deepcopy(template) if config.variable else template
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = m.camera("fixed").id
        self._ball = m.body("ball").id
        self._nominal_mass = float(m.body_mass[self._ball])
        self._string = m.tendon("string").id
        self._target = m.site("target").id
        self._ball_geom = m.geom("ball").id
        # x and z joints are declared together, so each pair is a contiguous slice
        # (slices are several times cheaper than fancy indexing on the hot path).
        joints = ("cup_x", "cup_z", "ball_x", "ball_z")
        q = {j: int(m.joint(j).qposadr[0]) for j in joints}
        v = {j: int(m.joint(j).dofadr[0]) for j in joints}
        self._cup_q = _pair(q["cup_x"], q["cup_z"])
        self._cup_v = _pair(v["cup_x"], v["cup_z"])
        self._ball_q = _pair(q["ball_x"], q["ball_z"])
        self._ball_v = _pair(v["ball_x"], v["ball_z"])
        self._ball_at = sensors - 4  # where the ball's channels start
        self._force = m.sensor("mount_force").adr[0]
        self._torque = m.sensor("mount_torque").adr[0]
        self._in_cup = 0  # consecutive steps with the ball in the cup
        self._caught = False

    def channels(self) -> tuple[tuple[str, str], ...]:
        c = self.config
        cup = (("cup x", "m"), ("cup z", "m"), ("cup vx", "m/s"), ("cup vz", "m/s"))
        out: list[tuple[str, str]] = []
        if c.variable:
            out += [("force x", "N"), ("force z", "N"), ("torque y", "N m")]
            out += list(cup) if c.proprio_in_stream else []
        else:
            out += cup
        if c.ball_in_stream:
            out += [("ball x", "m"), ("ball z", "m"), ("ball vx", "m/s")]
            out += [("ball vz", "m/s")]
        if c.action_in_stream:
            out += [("action x", "-1..1"), ("action z", "-1..1")]
        return tuple((name, f"{name} ({unit})") for name, unit in out)

    # -- physics ---------------------------------------------------------------

    def _sample(self, out: np.ndarray) -> None:
        d = self.data
        if self.config.variable:
            sd = d.sensordata
            out[0] = sd[self._force]
            out[1] = sd[self._force + 2]
            out[2] = sd[self._torque + 1]
            if self.config.proprio_in_stream:
                out[3:5] = d.qpos[self._cup_q]
                out[5:7] = d.qvel[self._cup_v]
        else:
            out[:2] = d.qpos[self._cup_q]
            out[2:4] = d.qvel[self._cup_v]
        if self.config.ball_in_stream:
            at = self._ball_at
            out[at : at + 2] = d.xpos[self._ball, [0, 2]]
            out[at + 2 : at + 4] = d.qvel[self._ball_v]
        if self.config.action_in_stream:
            out[-2:] = d.ctrl

    def in_cup(self) -> bool:
        d, m = self.data, self.model
        offset = np.abs(d.site_xpos[self._target, [0, 2]] - d.xpos[self._ball, [0, 2]])
        size = m.site_size[self._target, [0, 2]] - m.geom_size[self._ball_geom, 0]
        return bool(np.all(offset < size))

    def privileged(self) -> dict[str, Any]:
        d, m = self.data, self.model
        return {
            "cup_pos": d.qpos[self._cup_q].copy(),
            "cup_vel": d.qvel[self._cup_v].copy(),
            "ball_pos": d.xpos[self._ball, [0, 2]].copy(),
            "ball_vel": d.qvel[self._ball_v].copy(),
            "ball_mass": float(m.body_mass[self._ball]),
            "string_length": float(m.tendon_range[self._string, 1]),
            "in_cup": self._caught,
        }

    def _draw(self) -> np.ndarray:
        renderer = _shared_renderer(self.config.image_size)
        # Renderer.update_scene would build the scene from the template model.
        mujoco.mjv_updateScene(
            self.model,
            self.data,
            _SCENE_OPTION,
            None,
            self._camera,
            mujoco.mjtCatBit.mjCAT_ALL.value,
            renderer.scene,
        )
        return renderer.render().copy()

    def _reset_task(self) -> None:
        m, d = self.model, self.data
        if self.config.variable:
            m.body_mass[self._ball] = self._nominal_mass * self._rng.uniform(
                2 / 3, 4 / 3
            )
            m.tendon_range[self._string, 1] = NOMINAL_STRING * self._rng.uniform(
                2 / 3, 4 / 3
            )
        # As the suite: a random collision-free ball position under a centred cup.
        while True:
            mujoco.mj_resetData(m, d)
            bx = self._rng.uniform(-0.2, 0.2)
            d.qpos[self._ball_q] = (bx, self._rng.uniform(0.2, 0.5))
            mujoco.mj_forward(m, d)
            if d.ncon == 0:
                break
        self._in_cup = 0
        self._caught = self.in_cup()

    def _action(self, action: Any) -> np.ndarray:
        return np.clip(super()._action(action), -1.0, 1.0)

    def _advance(self, action: np.ndarray, xs: np.ndarray) -> None:
        m, d, variable = self.model, self.data, self.config.variable
        d.ctrl[:] = action
        unstable = instabilities(d)
        for k in range(self.config.N):
            mujoco.mj_step(m, d)
            if variable:
                # mj_step leaves sensors at the pre-step state; the force reading
                # must be the one at the sample's own time.
                mujoco.mj_forward(m, d)
            self._sample(xs[k])
        check_stable(d, unstable)

    def _reward(self) -> tuple[float, bool]:
        self._caught = self.in_cup()
        self._in_cup = self._in_cup + 1 if self._caught else 0
        return (1.0 if self._caught else -0.05), self._in_cup >= IN_CUP_TO_FINISH
