"""Cloth-Covering's scene: the table, block and cloth, dm_control's Jaco arm and
hand with position servos, the grasp's equality constraints, and the arm's
differential inverse kinematics (the task itself is `cloth`)."""

from __future__ import annotations

import functools
from pathlib import Path

import mujoco
import numpy as np

from infuser.sim.envs.rendering import make_renderer

PHYSICS_DT = 0.002
CLOTH_COUNT = 7  # odd, so one vertex sits at the centre
CLOTH_SPACING = 0.05
BLOCK_HALF = np.array([0.04, 0.04, 0.03])
HOME = np.array([0.4, 0.0, 0.25])
ARM_JOINTS = tuple(f"arm/joint_{i}" for i in range(1, 7))
FINGERS = tuple(f"arm/hand/finger_{i}" for i in range(1, 4))
# Geom groups: the arm in 1 so the reward renders can hide it; the block in 2.
ARM_GROUP, BLOCK_GROUP = 1, 2

_SCENE = f"""
<mujoco model="cloth_covering">
  <option timestep="{PHYSICS_DT}" integrator="Euler"/>
  <visual>
    <global offwidth="512" offheight="512"/>
    <quality offsamples="0"/>
  </visual>
  <worldbody>
    <light pos="0.4 0 1.5" dir="0 0 -1" directional="true"/>
    <geom name="table" type="plane" size="1 1 0.05" rgba="0.55 0.45 0.35 1"/>
    <camera name="top" pos="0.465 0 0.9" xyaxes="0 -1 0 1 0 0" fovy="40"/>
    <camera name="front" pos="1.15 0 0.8" xyaxes="0 1 0 -0.77 0 0.64" fovy="58"/>
    <body name="block" mocap="true" pos="0.45 0.15 {BLOCK_HALF[2]}">
      <geom name="block" type="box" size="{" ".join(map(str, BLOCK_HALF))}"
            rgba="0.85 0.15 0.1 1" group="{BLOCK_GROUP}"/>
    </body>
    <flexcomp name="cloth" type="grid" dim="2" radius="0.004" mass="0.06"
              count="{CLOTH_COUNT} {CLOTH_COUNT} 1"
              spacing="{CLOTH_SPACING} {CLOTH_SPACING} {CLOTH_SPACING}"
              pos="0.45 -0.15 0.005" rgba="0.2 0.4 0.9 1">
      <edge equality="true"/>
      <elasticity young="3e4" poisson="0.2" thickness="0.002" elastic2d="bend"/>
      <contact condim="3" selfcollide="none" friction="0.8" solref="0.004 1"/>
    </flexcomp>
  </worldbody>
</mujoco>
"""


def _kinova_dir() -> Path:
    import dm_control

    return Path(dm_control.__file__).parent / "third_party" / "kinova"


def _spec() -> mujoco.MjSpec:
    kinova = _kinova_dir()
    scene = mujoco.MjSpec.from_string(_SCENE)
    arm = mujoco.MjSpec.from_file(str(kinova / "jaco_arm.xml"))
    hand = mujoco.MjSpec.from_file(str(kinova / "jaco_hand.xml"))
    for part in (arm, hand):
        part.meshdir = str(kinova / "meshes_decimated")
        for geom in part.geoms:
            geom.contype = geom.conaffinity = 0
            geom.group = ARM_GROUP
        for body in part.bodies:
            # Gravity compensation, as on the real arm's controller, so the servos
            # only track the inverse kinematics.
            body.gravcomp = 1.0
    arm.attach(hand, prefix="hand/", site=arm.site("wristsite"))
    scene.attach(arm, prefix="arm/", frame=scene.worldbody.add_frame())
    for name in ARM_JOINTS:
        act = scene.add_actuator(name=name, target=name)
        act.trntype = mujoco.mjtTrn.mjTRN_JOINT
        act.set_to_position(kp=3000.0, dampratio=1.0)
    for name in FINGERS:
        act = scene.add_actuator(name=name, target=name)
        act.trntype = mujoco.mjtTrn.mjTRN_JOINT
        act.set_to_position(kp=10.0, dampratio=1.0)
    for i in range(CLOTH_COUNT * CLOTH_COUNT):
        eq = scene.add_equality(name=f"grasp_{i}")
        eq.type = mujoco.mjtEq.mjEQ_CONNECT
        eq.objtype = mujoco.mjtObj.mjOBJ_BODY
        eq.name1 = "arm/hand/hand"
        eq.name2 = f"cloth_{i}"
        eq.active = False
    return scene


@functools.cache
def template_model() -> mujoco.MjModel:
    return _spec().compile()


@functools.cache
def home_qpos() -> np.ndarray:
    """Arm joint angles with the grip point at HOME and the hand pointing down."""
    model = template_model()
    data = mujoco.MjData(model)
    ik = IK(model)
    q = np.array([0.0, 3.5, 1.5, 0.0, 0.0, 0.0])
    for _ in range(100):
        data.qpos[ik.qadr] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        q = q + ik.step(data, HOME)
    return wrap_into_range(model, ik, q)


def wrap_into_range(model: mujoco.MjModel, ik: IK, q: np.ndarray) -> np.ndarray:
    q = np.array(q)
    for k, j in enumerate(ik.joints):
        if model.jnt_limited[j]:
            lo, hi = model.jnt_range[j]
            q[k] = lo + np.mod(q[k] - lo, 2 * np.pi)
            if q[k] > hi:
                raise RuntimeError(f"No in-range home angle for {ARM_JOINTS[k]}.")
        else:
            q[k] = np.mod(q[k] + np.pi, 2 * np.pi) - np.pi
    return q


class IK:
    """One damped-least-squares step on the grip site's position and the hand's
    downward axis (the roll about it is left free)."""

    def __init__(self, model: mujoco.MjModel, damping: float = 0.02):
        self.model = model
        self.site = model.site("arm/hand/gripsite").id
        self.joints = [model.joint(n).id for n in ARM_JOINTS]
        self.qadr = np.array([model.jnt_qposadr[j] for j in self.joints])
        self.dadr = np.array([model.jnt_dofadr[j] for j in self.joints])
        self._jp = np.zeros((3, model.nv))
        self._jr = np.zeros((3, model.nv))
        self._damp = damping**2 * np.eye(5)

    def step(self, data: mujoco.MjData, target: np.ndarray) -> np.ndarray:
        mujoco.mj_jacSite(self.model, data, self._jp, self._jr, self.site)
        z = data.site_xmat[self.site].reshape(3, 3)[:, 2]
        # The site's z axis should point down: the error's rotation axis is z x -e_z,
        # which has no component about z itself, so two rows of the rotation suffice.
        err_rot = np.cross(z, [0.0, 0.0, -1.0])
        basis = np.linalg.svd(np.outer(z, z))[0][:, 1:].T  # 2 axes orthogonal to z
        J = np.vstack([self._jp[:, self.dadr], basis @ self._jr[:, self.dadr]])
        e = np.concatenate([target - data.site_xpos[self.site], basis @ err_rot])
        return J.T @ np.linalg.solve(J @ J.T + self._damp, e)


@functools.cache
def shared_renderer(size: int, segmentation: bool) -> mujoco.Renderer:
    """One renderer per process, kind and size: every CC environment draws the same
    geometry (only data differs), and a renderer takes a GL context to make."""
    renderer = make_renderer(template_model(), size)
    if segmentation:
        renderer.enable_segmentation_rendering()
    return renderer
