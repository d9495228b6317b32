"""Cloth-Covering (CC): a Kinova Jaco arm drapes a cloth over a block on a table.

- Scene: a table, a block at a random position, a 7 x 7 vertex MuJoCo flex cloth
  (30 cm square; edge lengths held by equality constraints, a little bending
  stiffness so it spreads rather than crumples when let go) at a random position
  clear of the block, and dm_control's Jaco arm with its three-finger hand. Physics
  step 2 ms; a control step is N = 20 physics steps (40 ms, 25 Hz); 120 control
  steps per episode.
- Action (5): the change of the grip point's Cartesian target (3, in [-1, 1], times
  2 cm per control step) and the gripper command as two logits (open, close).
  Differential inverse kinematics (damped least squares on the grip site's position
  and the hand's downward axis) turns the target into joint targets for position
  servos on the six arm joints.
- Grasping: closing the gripper binds the cloth vertices inside the hand (within
  5.8 cm of the grip point across, 3 cm along) to the hand with equality
  constraints switched on at run time; opening releases them. A physical pinch of
  a flex between three mesh fingers needs a far smaller time step and many more
  contacts than the 100 control steps/s this task must run at, and the task is
  about where the cloth goes, not about the pinch. The arm has no contacts for the
  same reason; nothing in the task brings it near the table.
- High-rate sample (n = 28) at every physics step (or every `sensor_every`-th):
  sin and cos of the six arm joint angles, the three finger angles, the nine joint
  velocities, the grip point's position and the gripper status (1 closed, 0 open).
- Reward: the fraction of the block covered, 1 - visible / total block pixels, from
  segmentation renders of a fixed camera above the table. The arm is hidden in both
  renders, so only the cloth covers; the total comes from a render with the cloth
  hidden as well (once per episode: the block does not move).
- Images: RGB from a fixed camera facing the arm across the table, every T control
  steps (T0 = 10), dropped with probability p_drop. Privileged state lives in
  `info`, never in the observation.

The scene, the arm's model and its inverse kinematics are in `cloth_scene`.
"""

from __future__ import annotations

import copy
import dataclasses
from typing import Any, ClassVar

import mujoco
import numpy as np

from infuser.core.actions import ActionSpec
from infuser.sim.envs.cloth_scene import (
    ARM_GROUP,
    ARM_JOINTS,
    BLOCK_HALF,
    CLOTH_COUNT,
    CLOTH_SPACING,
    FINGERS,
    HOME,
    IK,
    PHYSICS_DT,
    home_qpos,
    shared_renderer,
    template_model,
)
from infuser.sim.envs.multirate import (
    MultiRateConfig,
    MultiRateEnv,
    check_stable,
    instabilities,
)

STEP_LENGTH = 0.02  # metres of target motion per unit action per control step
GRASP_RADIUS = 0.058
# Vertices within this height of the grip point bind. 3 cm made the grasp work in
# a one-step window of the descent (one step early the grip was 3.3 cm up, two
# steps 4.8 cm); 5 cm forgives a close one or two steps early.
GRASP_DEPTH = 0.05
# Where the grip point may be commanded: above the table, within the arm's reach.
WORKSPACE = np.array([[0.25, -0.4, 0.015], [0.7, 0.4, 0.4]])
FINGER_OPEN, FINGER_CLOSED = 0.2, 1.1
# 28 proprioceptive channels, then the commanded grip target (3): the controller
# integrates the actions into it, and a policy cannot infer it from the rest.
SENSOR_DIM = 31
# As a plain int: comparing an array with the enum itself goes element by element
# through Python (2.7 ms for a 64x64 frame).
_GEOM = int(mujoco.mjtObj.mjOBJ_GEOM)


@dataclasses.dataclass(frozen=True)
class ClothConfig(MultiRateConfig):
    T: int = 10
    max_steps: int = 120
    reward_size: int = 128  # the segmentation renders: ~300 block pixels
    N: int = 20
    # Take a high-rate sample every `sensor_every` physics steps: 1 is the full
    # 500 Hz; 5 gives 100 Hz, five times fewer CDE steps per window to train.
    sensor_every: int = 1
    OBSERVED: ClassVar[tuple[str, ...]] = (
        *MultiRateConfig.OBSERVED,
        "N",
        "sensor_every",
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.reward_size < 16:
            raise ValueError(f"reward_size must be >= 16, got {self.reward_size}.")
        if not 2 <= self.N <= 100:
            raise ValueError(
                f"N (physics steps per control step) must be in [2, 100], got {self.N}."
            )
        if self.sensor_every < 1 or self.N % self.sensor_every:
            raise ValueError(
                f"sensor_every must be a positive divisor of N={self.N}, "
                f"got {self.sensor_every}."
            )

    @property
    def control_dt(self) -> float:
        return self.N * PHYSICS_DT

    @property
    def samples_per_step(self) -> int:
        return self.N // self.sensor_every

    @property
    def sample_dt(self) -> float:
        return self.sensor_every * PHYSICS_DT


class ClothEnv(MultiRateEnv):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 25}
    # Move x, y, z, then the gripper (stored as 0/1, taken as open/close logits).
    action_spec = ActionSpec(continuous=3, binary=1)
    config: ClothConfig

    def __init__(self, config: ClothConfig = ClothConfig()):
        super().__init__(config, SENSOR_DIM)
        # Each environment owns a model copy: grasping rewrites constraint anchors.
        self.model = copy.deepcopy(template_model())
        m = self.model
        self.data = mujoco.MjData(m)
        self._ik = IK(m)
        self._fingers_q = np.array([m.jnt_qposadr[m.joint(n).id] for n in FINGERS])
        self._fingers_v = np.array([m.jnt_dofadr[m.joint(n).id] for n in FINGERS])
        self._arm_ctrl = np.array([m.actuator(n).id for n in ARM_JOINTS])
        self._finger_ctrl = np.array([m.actuator(n).id for n in FINGERS])
        self._hand = m.body("arm/hand/hand").id
        self._block_mocap = m.body_mocapid[m.body("block").id]
        self._block_geom = m.geom("block").id
        self._verts = m.flex_vertbodyid[: CLOTH_COUNT * CLOTH_COUNT].copy()
        # Each vertex body has three slide joints (x, y, z) at consecutive addresses.
        self._vert_q = np.array([m.jnt_qposadr[m.body_jntadr[b]] for b in self._verts])
        self._grasp_eq = np.array(
            [m.equality(f"grasp_{i}").id for i in range(len(self._verts))]
        )
        self._verts_rest = m.body_pos[self._verts].copy()
        self._target = HOME.copy()
        self._closed = False
        self._block_pixels = 1
        self._coverage = 0.0
        self._seg_option = mujoco.MjvOption()
        self._seg_option.geomgroup[ARM_GROUP] = 0
        self._total_option = mujoco.MjvOption()
        self._total_option.geomgroup[ARM_GROUP] = 0
        self._total_option.flexgroup[:] = 0

    # -- physics ---------------------------------------------------------------

    def grip_point(self) -> np.ndarray:
        return self.data.site_xpos[self._ik.site].copy()

    def cloth_vertices(self) -> np.ndarray:
        return self.data.xpos[self._verts].copy()

    def channels(self) -> tuple[tuple[str, str], ...]:
        groups = (
            ("joint angle sin", "", 6),
            ("joint angle cos", "", 6),
            ("finger angle", "rad", 3),
            ("joint velocity", "rad/s", 6),
            ("finger velocity", "rad/s", 3),
            ("grip point", "m", 3),
            ("gripper closed", "0/1", 1),
            ("grip target", "m", 3),
        )
        return tuple(
            (group, f"{group} {i + 1}" + (f" ({unit})" if unit else ""))
            for group, unit, n in groups
            for i in range(n)
        )

    def _sample(self, out: np.ndarray) -> None:
        d, ik = self.data, self._ik
        q = d.qpos[ik.qadr]
        out[0:6] = np.sin(q)
        out[6:12] = np.cos(q)
        out[12:15] = d.qpos[self._fingers_q]
        out[15:21] = d.qvel[ik.dadr]
        out[21:24] = d.qvel[self._fingers_v]
        out[24:27] = d.site_xpos[ik.site]
        out[27] = float(self._closed)
        out[28:31] = self._target

    def _grasp(self) -> None:
        """Bind the cloth vertices near the grip point to the hand where they are.
        Called at every step the hand is closed, so a hand that closed early, or
        opened and closed again, still picks up the cloth it comes down on."""
        m, d = self.model, self.data
        grip = d.site_xpos[self._ik.site]
        verts = d.xpos[self._verts]
        # Inside the closed hand: a short cylinder about the grip point.
        near = (np.linalg.norm(verts[:, :2] - grip[:2], axis=1) < GRASP_RADIUS) & (
            np.abs(verts[:, 2] - grip[2]) < GRASP_DEPTH
        )
        hand_pos = d.xpos[self._hand]
        hand_rot = d.xmat[self._hand].reshape(3, 3)
        for i in np.flatnonzero(near & (d.eq_active[self._grasp_eq] == 0)):
            eq = self._grasp_eq[i]
            m.eq_data[eq, 0:3] = hand_rot.T @ (verts[i] - hand_pos)
            m.eq_data[eq, 3:6] = 0.0
            d.eq_active[eq] = 1

    def _release(self) -> None:
        self.data.eq_active[self._grasp_eq] = 0

    def grasped(self) -> int:
        return int(self.data.eq_active[self._grasp_eq].sum())

    def _segment(self, option: mujoco.MjvOption) -> np.ndarray:
        renderer = shared_renderer(self.config.reward_size, True)
        renderer.update_scene(self.data, camera="top", scene_option=option)
        seg = renderer.render()
        return (seg[..., 0] == self._block_geom) & (seg[..., 1] == _GEOM)

    def coverage(self) -> float:
        visible = int(self._segment(self._seg_option).sum())
        return 1.0 - visible / self._block_pixels

    def privileged(self) -> dict[str, Any]:
        verts = self.cloth_vertices()
        return {
            "grip_pos": self.grip_point(),
            "target": self._target.copy(),
            "gripper_closed": float(self._closed),
            "grasped": float(self.grasped()),
            "block_pos": self.data.mocap_pos[self._block_mocap].copy(),
            "cloth_centre": verts[len(verts) // 2].copy(),
            "cloth_vertices": verts,
            "coverage": self._coverage,
        }

    def _draw(self) -> np.ndarray:
        renderer = shared_renderer(self.config.image_size, False)
        renderer.update_scene(self.data, camera="front")
        return renderer.render().copy()

    def _reset_task(self) -> None:
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        block, cloth = _layout(self._rng)
        d.mocap_pos[self._block_mocap] = [*block, BLOCK_HALF[2]]
        centre = self._verts_rest[len(self._verts) // 2]
        shift = np.array([*cloth, 0.0]) - np.array([*centre[:2], 0.0])
        for k in range(3):
            d.qpos[self._vert_q + k] = shift[k]
        d.qpos[self._ik.qadr] = home_qpos()
        d.qpos[self._fingers_q] = FINGER_OPEN
        d.ctrl[self._arm_ctrl] = home_qpos()
        d.ctrl[self._finger_ctrl] = FINGER_OPEN
        self._release()
        self._target = HOME.copy()
        self._closed = False
        # Invariant from here on: mj_step1 has run for the current state, so the
        # kinematics (grip point, vertex positions) are those of the present.
        mujoco.mj_forward(m, d)
        self._block_pixels = int(self._segment(self._total_option).sum())
        if self._block_pixels == 0:
            raise RuntimeError("The block is outside the reward camera's view.")
        self._coverage = self.coverage()

    def _action(self, action: Any) -> np.ndarray:
        a = np.asarray(action, np.float64)
        if a.shape != (5,):
            raise ValueError(
                f"action must have shape (5,) (move x, y, z, open and close logits), "
                f"got shape {a.shape}."
            )
        return super()._action(a)

    def _advance(self, action: np.ndarray, xs: np.ndarray) -> None:
        m, d, c = self.model, self.data, self.config
        move = np.clip(action[:3], -1.0, 1.0) * STEP_LENGTH
        self._target = np.clip(self._target + move, WORKSPACE[0], WORKSPACE[1])
        close = bool(action[4] > action[3])
        if close:
            self._grasp()
        elif self._closed:
            self._release()
        self._closed = close
        d.ctrl[self._finger_ctrl] = FINGER_CLOSED if close else FINGER_OPEN
        d.ctrl[self._arm_ctrl] = d.qpos[self._ik.qadr] + self._ik.step(d, self._target)
        unstable = instabilities(d)
        for k in range(c.N):
            mujoco.mj_step2(m, d)
            mujoco.mj_step1(m, d)
            if (k + 1) % c.sensor_every == 0:
                self._sample(xs[(k + 1) // c.sensor_every - 1])
        check_stable(d, unstable)

    def _reward(self) -> tuple[float, bool]:
        # The reward is a render too: render=False turns off only the images.
        self._coverage = self.coverage()
        return self._coverage, False


def _layout(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Block and cloth centres on the table, far enough apart that the cloth starts
    clear of the block."""
    half_cloth = (CLOTH_COUNT - 1) * CLOTH_SPACING / 2
    clear = half_cloth + BLOCK_HALF[0] + 0.03
    while True:
        block = rng.uniform([0.35, -0.25], [0.58, 0.25])
        cloth = rng.uniform([0.35, -0.25], [0.58, 0.25])
        if np.abs(block - cloth).max() > clear:
            return block, cloth
