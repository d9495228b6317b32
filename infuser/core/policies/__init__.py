"""The four HCT policies, ACT, and the contract they share."""

from __future__ import annotations

from jaxtyping import PRNGKeyArray

from infuser.core.config import PolicyConfig
from infuser.core.normalise import Normaliser
from infuser.core.policies.act import ACT as ACT
from infuser.core.policies.base import AbstractPolicy as AbstractPolicy
from infuser.core.policies.base import IntervalPolicy as IntervalPolicy
from infuser.core.policies.base import OnlineState as OnlineState
from infuser.core.policies.base import StepPolicy as StepPolicy
from infuser.core.policies.base import advance as advance
from infuser.core.policies.base import context as context
from infuser.core.policies.base import embed as embed
from infuser.core.policies.base import embed_batch as embed_batch
from infuser.core.policies.base import flow as flow
from infuser.core.policies.base import flow_embedded as flow_embedded
from infuser.core.policies.base import flow_passing_memory as flow_passing_memory
from infuser.core.policies.base import passed_memory as passed_memory
from infuser.core.policies.infuser import InFuser as InFuser
from infuser.core.policies.masb import MASB as MASB
from infuser.core.policies.ndp import NDP as NDP
from infuser.core.policies.online import online_memory as online_memory
from infuser.core.policies.online import online_restart as online_restart
from infuser.core.policies.online import online_start as online_start
from infuser.core.policies.online import online_step as online_step
from infuser.core.policies.sb import SB as SB

POLICIES: dict[str, type[AbstractPolicy]] = {
    "infuser": InFuser,
    "sb": SB,
    "masb": MASB,
    "ndp": NDP,
    "act": ACT,
}


def make_policy(
    config: PolicyConfig, norm: Normaliser | None = None, *, key: PRNGKeyArray
) -> AbstractPolicy:
    """Build the policy named by `config.model`."""
    try:
        cls = POLICIES[config.model]
    except KeyError:
        raise ValueError(
            f"Unknown model {config.model!r}; expected one of {sorted(POLICIES)}."
        ) from None
    if norm is None:
        norm = Normaliser.identity(
            config.image_shape[2], config.sensor_dim, config.action
        )
    return cls(config, norm, key=key)  # type: ignore[call-arg, arg-type]
