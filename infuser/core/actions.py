"""An action space: continuous dimensions, then binary ones. NumPy only, so that
environments and experts import it without JAX."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np


@dataclasses.dataclass(frozen=True)
class ActionSpec:
    """`continuous` real dimensions, then `binary` dimensions emitted as 2 logits."""

    continuous: int
    binary: int = 0

    def __post_init__(self) -> None:
        if self.continuous < 0 or self.binary < 0 or self.continuous + self.binary == 0:
            raise ValueError(
                f"ActionSpec needs a positive number of dimensions, got "
                f"continuous={self.continuous}, binary={self.binary}."
            )

    @property
    def dim(self) -> int:
        """Dimensions of an action as stored in a dataset (binary as 0/1)."""
        return self.continuous + self.binary

    @property
    def out_dim(self) -> int:
        """Dimensions of the raw policy output (binary as two logits each)."""
        return self.continuous + 2 * self.binary

    def stored(self, env_action: Any) -> Any:
        """An environment's action (binary dims as two logits each) as a dataset
        stores it (binary dims as 0/1, 1 where the second logit is larger)."""
        a = np.asarray(env_action)
        if a.shape[-1] != self.out_dim:
            raise ValueError(
                f"Expected actions with {self.out_dim} dims ({self.continuous} "
                f"continuous, {self.binary} binary as 2 logits), got {a.shape[-1]}."
            )
        m = self.continuous
        logits = a[..., m:].reshape(*a.shape[:-1], self.binary, 2)
        binary = (logits[..., 1] > logits[..., 0]).astype(a.dtype)
        return np.concatenate([a[..., :m], binary], axis=-1)

    def for_env(self, action: Any) -> Any:
        """A stored-form action (binary dims as 0/1) as an environment takes it:
        each binary dim as logits (1, -1) for 0 and (-1, 1) for 1."""
        a = np.asarray(action)
        m = self.continuous
        b = a[..., m:] > 0.5
        logits = np.stack([np.where(b, -1.0, 1.0), np.where(b, 1.0, -1.0)], -1)
        logits = logits.reshape(*a.shape[:-1], 2 * self.binary).astype(a.dtype)
        return np.concatenate([a[..., :m], logits], axis=-1)
