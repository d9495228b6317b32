"""The scripted Cloth-Covering expert: with the cloth and block positions at reset
(what the first image shows) it moves the grip point over the cloth's centre,
descends, closes, lifts, carries the cloth over the block, lowers it and opens.
It steers by the measured grip point, which the policy observes, not by the
environment's internal commanded target."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from infuser.sim.envs.cloth import STEP_LENGTH
from infuser.sim.envs.cloth_scene import BLOCK_HALF

OPEN = np.array([1.0, -1.0])
CLOSE = np.array([-1.0, 1.0])


@dataclasses.dataclass(frozen=True)
class ClothExpertConfig:
    travel_height: float = 0.2
    grasp_height: float = 0.012  # grip point above the cloth's centre vertex
    release_height: float = 0.05  # grip point above the block's top
    tolerance: float = 0.012  # how close the grip point must come to a waypoint
    close_steps: int = 2  # control steps to hold still while the grasp takes


class ClothExpert:
    """Stateful: the phase advances as waypoints are reached, and restarts when an
    episode does (info["step"] == 0)."""

    def __init__(self, config: ClothExpertConfig = ClothExpertConfig()):
        self.config = config
        self._plan: list[tuple[np.ndarray, np.ndarray, int]] = []
        self._phase = 0
        self._wait = 0

    def _waypoints(self, p: dict[str, Any]) -> list[tuple[np.ndarray, np.ndarray, int]]:
        """(goal, gripper, control steps to dwell once there)."""
        c = self.config
        cloth = np.asarray(p["cloth_centre"])
        block = np.asarray(p["block_pos"])
        above_cloth = np.array([*cloth[:2], c.travel_height])
        at_cloth = np.array([*cloth[:2], cloth[2] + c.grasp_height])
        above_block = np.array([*block[:2], c.travel_height])
        at_block = np.array([*block[:2], block[2] + BLOCK_HALF[2] + c.release_height])
        return [
            (above_cloth, OPEN, 0),
            (at_cloth, OPEN, 0),
            (at_cloth, CLOSE, c.close_steps),
            (above_cloth, CLOSE, 0),
            (above_block, CLOSE, 0),
            (at_block, CLOSE, 0),
            (at_block, OPEN, c.close_steps),
            (above_block, OPEN, 0),
        ]

    # The waypoints above and at the block, while the cloth hangs from the hand.
    _over_block = (4, 5)

    def _goal(self, p: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, int]:
        goal, grip, dwell = self._plan[self._phase]
        if self._phase in self._over_block:
            # A cloth held off its centre hangs to one side: aim the cloth's
            # centroid, not the hand, at the block.
            verts = np.asarray(p["cloth_vertices"])
            offset = np.asarray(p["grip_pos"])[:2] - verts[:, :2].mean(0)
            goal = np.array([*(goal[:2] + offset), goal[2]])
        return goal, grip, dwell

    def __call__(self, info: dict[str, Any]) -> np.ndarray:
        p = info["privileged"]
        if info["step"] == 0:
            # Waypoints are fixed at the start: the cloth's centre moves once held.
            self._plan = self._waypoints(p)
            self._phase, self._wait = 0, 0
        goal, grip, dwell = self._goal(p)
        arrived = np.linalg.norm(goal - p["grip_pos"]) < self.config.tolerance
        if arrived and self._phase < len(self._plan) - 1:
            if self._wait >= dwell:
                self._phase, self._wait = self._phase + 1, 0
                goal, grip, dwell = self._goal(p)
            else:
                self._wait += 1
        move = np.clip((goal - np.asarray(p["grip_pos"])) / STEP_LENGTH, -1.0, 1.0)
        return np.concatenate([move, grip]).astype(np.float32)
