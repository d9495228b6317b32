"""A policy trained by LeRobot's own trainer, run closed loop in our environments:
the reference that checks our ACT against LeRobot's (the [lerobot] extra's
environment, `make lerobot`).

The adapter feeds LeRobot what its own evaluation feeds it, frame by frame at the
control rate: `observation.image` (the newest image, held between images, as
`infuser export lerobot` writes it) and `observation.state` (the high-rate sample
at the control step's own time). The policy's own pre- and post-processors
(normalisation) and its `select_action` (with its own chunk queue or temporal
ensemble) do the rest, so what runs is what LeRobot would run.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from infuser.sim.env_pool import guarded_step
from infuser.sim.evaluate import Rollout

try:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import torch
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors
except ImportError as e:  # pragma: no cover - depends on the environment
    raise ImportError(
        "Running a LeRobot policy needs the [lerobot] extra, which lives in its own "
        f"environment (`make lerobot`): {e}"
    ) from e

IMAGE = "observation.image"
STATE = "observation.state"


class LeRobotPolicy:
    """A LeRobot checkpoint (`pretrained_model` directory) acting on our
    observations."""

    def __init__(self, path: str | Path):
        path = Path(path)
        if not (path / "config.json").is_file():
            raise FileNotFoundError(
                f"No LeRobot policy at {path} (no config.json); give the "
                "`pretrained_model` directory the trainer saved."
            )
        cfg = PreTrainedConfig.from_pretrained(path)
        cfg.device = "cpu"
        self.policy = get_policy_class(cfg.type).from_pretrained(path, config=cfg)
        self.policy.eval()
        self.pre, self.post = make_pre_post_processors(cfg, pretrained_path=str(path))
        # ACT reads the image features and `observation.state` alone; the
        # export's other state-like features (the high-rate block, the camera's
        # age) are in its config but never reach the model.
        missing = {IMAGE, STATE} - set(cfg.input_features)
        if missing:
            raise ValueError(
                f"{path} reads {sorted(cfg.input_features)}, without "
                f"{sorted(missing)}; the adapter gives {[IMAGE, STATE]} (a dataset "
                "from `infuser export lerobot`)."
            )

    def reset(self) -> None:
        self.policy.reset()

    @torch.no_grad()
    def act(self, image: np.ndarray, state: np.ndarray) -> np.ndarray:
        """The action for one frame: the newest image (H x W x C uint8) and the
        sample at the frame's time."""
        action = self.post(self.policy.select_action(self.pre(frame(image, state))))
        return np.asarray(action, np.float32).reshape(-1)


def frame(image: np.ndarray, state: np.ndarray) -> dict[str, torch.Tensor]:
    """One frame as a LeRobot dataset item holds it (the preprocessor adds the
    batch dimension): the image C x H x W in [0, 1], the state as float32."""
    pixels = torch.from_numpy(np.ascontiguousarray(image)).float() / 255.0
    return {
        IMAGE: pixels.permute(2, 0, 1),
        STATE: torch.from_numpy(np.asarray(state, np.float32)),
    }


def lerobot_rollouts(
    make_env: Callable[[], Any], policy: LeRobotPolicy, seeds: list[int]
) -> list[Rollout]:
    """One closed-loop rollout per seed, as `infuser eval` scores them."""
    out = []
    for seed in seeds:
        env = make_env()
        obs, _ = env.reset(seed=seed)
        policy.reset()
        image = obs["image"]
        rewards: list[float] = []
        failed = None
        k = 0
        while True:
            if obs["image_new"]:
                image = obs["image"]
            a = policy.act(image, obs["x"][-1])
            step, failed = guarded_step(env, env.action_spec.for_env(a), k)
            if step is None:
                break
            obs, r, term, trunc, _ = step
            rewards.append(r)
            k += 1
            if term or trunc:
                break
        out.append(
            Rollout(
                seed,
                float(np.sum(rewards)),
                float(np.max(rewards)) if rewards else 0.0,
                len(rewards),
                failed=failed,
            )
        )
    return out
