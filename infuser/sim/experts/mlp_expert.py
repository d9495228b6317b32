"""An MLP expert on privileged Ball-in-Cup state, trained by an evolution strategy.

Features: cup position and velocity, ball position relative to the cup and ball
velocity (vBiC adds ball mass and string length relative to nominal), each scaled to
order one. The network is small (two tanh layers) so that a population of them can
be evaluated in lockstep with one matrix product per control step.
"""

from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path
from typing import Any

import numpy as np

from infuser.sim.envs.ball_in_cup import NOMINAL_STRING

WEIGHTS_DIR = Path(__file__).parent / "weights"
NOMINAL_MASS = 0.0654498469497874


# The string runs from the ball to a site 0.108 m below the cup body's origin.
_ANCHOR = np.array([0.0, -0.108])
EXTRA_FEATURES = 5


def string_vector(priv: dict[str, Any]) -> np.ndarray:
    """From the string's anchor under the cup to the ball (x, z)."""
    return priv["ball_pos"] - np.array([0.0, 0.6]) - priv["cup_pos"] - _ANCHOR


def base_inputs(variable: bool) -> int:
    return 10 if variable else 8


def expert_name(env: str, blind: bool = False) -> str:
    """The name a shipped expert's weights go by: `vbic`, or `vbic-blind`."""
    return f"{env}-blind" if blind else env


def expert_env(name: str) -> str:
    """The environment a named expert acts in: `vbic` for `vbic-blind`."""
    return name.partition("-")[0]


def check_expert_for(name: str, env: str) -> None:
    if expert_env(name) != env:
        raise ValueError(f"Expert {name!r} is not an expert for {env!r}.")


# Where the episode's parameters (ball mass, string length) sit among the features.
PARAMETER_COLUMNS = (8, 9)


def feature_flags(env: str, inputs: int) -> tuple[bool, bool]:
    """(parametric, extended) of an expert for `env` on `inputs` features. A vBiC
    expert either sees the episode's ball mass and string length (the privileged
    expert) or not (blind: it acts on what a robot can measure)."""
    for parametric in (True, False) if env == "vbic" else (False,):
        for extended in (False, True):
            if inputs == base_inputs(parametric) + EXTRA_FEATURES * extended:
                return parametric, extended
    raise ValueError(f"No {env} expert takes {inputs} features.")


def features(
    priv: dict[str, Any], variable: bool, extended: bool = False
) -> np.ndarray:
    """Without `extended`: positions and velocities (and vBiC's parameters). With it,
    also the string's direction, slack and angular and radial rates, which a swing
    is planned in and which a small MLP finds hard to compute from positions."""
    cup, ball = priv["cup_pos"], priv["ball_pos"] - np.array([0.0, 0.6])
    f = [
        cup / 0.3,
        priv["cup_vel"] / 2.0,
        (ball - cup) / 0.3,
        priv["ball_vel"] / 3.0,
    ]
    if variable:
        f.append(
            np.array(
                [
                    priv["ball_mass"] / NOMINAL_MASS - 1.0,
                    priv["string_length"] / NOMINAL_STRING - 1.0,
                ]
            )
            * 3.0
        )
    if extended:
        # A blind expert measures slack against the nominal string: the episode's
        # length is as hidden from it as from the policy.
        length = priv["string_length"] if variable else NOMINAL_STRING
        r = string_vector(priv)
        v = priv["ball_vel"] - priv["cup_vel"]
        d = max(float(np.hypot(*r)), 1e-6)
        ang = (r[0] * v[1] - r[1] * v[0]) / d**2
        f += [
            r / d,
            np.array(
                [
                    5.0 * (d / length - 1.0),
                    ang / 10.0,
                    float(r @ v) / d / 3.0,
                ]
            ),
        ]
    return np.concatenate(f).astype(np.float64)


@dataclasses.dataclass(frozen=True)
class MLPShape:
    inputs: int
    hidden: int = 32
    outputs: int = 2

    @property
    def size(self) -> int:
        h, i, o = self.hidden, self.inputs, self.outputs
        return i * h + h + h * h + h + h * o + o


def unflatten(shape: MLPShape, theta: np.ndarray) -> list[np.ndarray]:
    i, h, o = shape.inputs, shape.hidden, shape.outputs
    sizes = [(i, h), (h,), (h, h), (h,), (h, o), (o,)]
    out, k = [], 0
    for s in sizes:
        n = int(np.prod(s))
        out.append(theta[..., k : k + n].reshape(*theta.shape[:-1], *s))
        k += n
    return out


def widen(shape: MLPShape, theta: np.ndarray, inputs: int) -> np.ndarray:
    """The same function on more inputs: zero first-layer weights for the new ones."""
    w1 = theta[: shape.inputs * shape.hidden].reshape(shape.inputs, shape.hidden)
    extra = np.zeros((inputs - shape.inputs, shape.hidden))
    rest = theta[shape.inputs * shape.hidden :]
    return np.concatenate([w1.reshape(-1), extra.reshape(-1), rest])


def drop_inputs(
    shape: MLPShape, theta: np.ndarray, columns: tuple[int, ...]
) -> np.ndarray:
    """The net on fewer inputs: those in `columns` held at zero (their nominal
    value), so the function on the remaining inputs is unchanged."""
    w1 = theta[: shape.inputs * shape.hidden].reshape(shape.inputs, shape.hidden)
    keep = [i for i in range(shape.inputs) if i not in columns]
    rest = theta[shape.inputs * shape.hidden :]
    return np.concatenate([w1[keep].reshape(-1), rest])


def forward(shape: MLPShape, theta: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Batched: theta [P, size], x [P, inputs] -> actions [P, outputs] in [-1, 1]."""
    w1, b1, w2, b2, w3, b3 = unflatten(shape, theta)
    h = np.tanh(np.einsum("pi,pih->ph", x, w1) + b1)
    h = np.tanh(np.einsum("pi,pih->ph", h, w2) + b2)
    return np.tanh(np.einsum("pi,pio->po", h, w3) + b3)


@dataclasses.dataclass(frozen=True)
class MLPExpert:
    env: str
    shape: MLPShape
    theta: np.ndarray

    @functools.cached_property
    def _flags(self) -> tuple[bool, bool]:
        # Once, not on every control step.
        return feature_flags(self.env, self.shape.inputs)

    @property
    def variable(self) -> bool:
        """Whether it reads the episode's ball mass and string length."""
        return self._flags[0]

    @property
    def extended(self) -> bool:
        return self._flags[1]

    def __call__(self, info: dict[str, Any]) -> np.ndarray:
        x = features(info["privileged"], *self._flags)[None]
        return forward(self.shape, self.theta[None], x)[0].astype(np.float32)

    def save(self, path: Path, meta: dict[str, Any]) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path.with_suffix(".npz"), theta=self.theta)
        info = {"env": self.env, "shape": dataclasses.asdict(self.shape), **meta}
        path.with_suffix(".json").write_text(json.dumps(info, indent=2) + "\n")


def load_expert(name: str, directory: Path = WEIGHTS_DIR) -> MLPExpert:
    """The shipped expert `name`: an environment's, or `vbic-blind`."""
    base = directory / f"{name}_expert"
    env = expert_env(name)
    try:
        meta = json.loads(base.with_suffix(".json").read_text())
        with np.load(base.with_suffix(".npz"), allow_pickle=False) as z:
            theta = np.asarray(z["theta"], np.float64)
    except FileNotFoundError:
        raise ValueError(
            f"No expert weights for {name!r} in {directory}; train them with "
            f"`infuser expert train --env {env}`."
        ) from None
    shape = MLPShape(**meta["shape"])
    if theta.shape != (shape.size,):
        raise ValueError(
            f"Expert weights for {name!r} have shape {theta.shape}, "
            f"expected ({shape.size},)."
        )
    return MLPExpert(env, shape, theta)
