"""The contract every policy shares, and the one integrator the HCT policies run on.

An HCT policy (`IntervalPolicy`) is an image encoder plus three maps over a latent
`state`:

- `initial_state(z_s, x0)`: the state at tau = 0 from the image embedding and the
  first high-rate sample (so u(0) depends on (s, x(0)) only),
- `drift(z_s, state, X, dX)`: d state / ds, given the control path X = [xhat, tau]
  and its derivative dX/ds at solver time s,
- `readout(z_s, state, X)`: the raw output u(s),
- `latent(z_s, state, X)`: the latent z_o(s) of the paper's shared fusion F_o.

With `PolicyConfig.memory`, "z_s" in these maps is the context [embedding, memory],
where the memory is `Fusion.memory` of the previous interval's final latent (zeros
for an episode's first interval): the hybrid reset with memory.

`advance` integrates one control interval piece by piece, one solver step per piece
(or `substeps`), so no step straddles a kink of the per-interval path. `flow` is
nothing but `advance` scanned over a window's intervals, and the online form
(`online`) calls the same `advance` one interval at a time, which is why both give
the same actions.

A `StepPolicy` (ACT) acts only at control steps and brings its own online form and
window; the functions here hand them to it, so every caller (training, the
evaluator, the controller) takes either kind the same way.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Scalar

from infuser.core.config import PolicyConfig
from infuser.core.interpolation import PiecewisePath, window_paths
from infuser.core.nn import ImageEncoder
from infuser.core.normalise import Normaliser
from infuser.core.policies._common import Fusion
from infuser.core.solvers import explicit_step, make_solver, stages

State = Any  # a PyTree of arrays; its structure is the policy's own
# integrand(raw_output, tau, interval) -> running cost density, integrated
# against dtau; `interval` is the control interval of the window the solver is
# in (a stage at an interval's end has tau on the next one's knot).
Integrand = Callable[[Array, Array, Array], Scalar]
# The same within one control interval: (raw_output, tau) -> cost density.
IntervalCost = Callable[[Array, Array], Scalar]


class OnlineState(eqx.Module):
    """What the online form carries between control steps."""

    z_s: Float[Array, " e"]
    memory: Float[Array, " mem"]  # what this interval started with
    state: Any
    last_tau: Scalar
    last_x: Float[Array, " n"]


class AbstractPolicy(eqx.Module):
    """What every policy has: an image encoder, a normaliser and its config."""

    config: eqx.AbstractVar[PolicyConfig]
    encoder: eqx.AbstractVar[ImageEncoder]
    norm: eqx.AbstractVar[Normaliser]

    @abc.abstractmethod
    def penalty(self) -> Scalar:
        """Weight regulariser added to the training loss (l2 of the CDE field)."""


class IntervalPolicy(AbstractPolicy):
    """An HCT policy: its latent runs over each image's interval in continuous
    time, on the maps below and the integrator of this module."""

    fusion: eqx.AbstractVar[Fusion]

    @abc.abstractmethod
    def initial_state(self, z_s: Float[Array, " e"], x0: Float[Array, " n"]) -> State:
        """The latent at tau = 0."""

    @abc.abstractmethod
    def drift(
        self,
        z_s: Float[Array, " e"],
        state: State,
        X: Float[Array, " n1"],
        dX: Float[Array, " n1"],
    ) -> State:
        """d state / ds along the control path."""

    @abc.abstractmethod
    def readout(
        self, z_s: Float[Array, " e"], state: State, X: Float[Array, " n1"]
    ) -> Float[Array, " out"]:
        """The raw output (normalised continuous actions, then logit pairs)."""

    @abc.abstractmethod
    def latent(
        self, z_s: Float[Array, " e"], state: State, X: Float[Array, " n1"]
    ) -> Float[Array, " d"]:
        """z_o at X: what the interval passes on through the memory."""


class StepPolicy(AbstractPolicy):
    """A policy that acts only at control steps (ACT). It steps its own online
    form and window; what it carries from step to step, across images too, is
    its "memory", which the runtime passes on as it does an HCT policy's."""

    @abc.abstractmethod
    def restart(
        self, z_s: Float[Array, " e"], x0: Float[Array, " n"], memory: Array | None
    ) -> tuple[OnlineState, Float[Array, " out"]]:
        """`online_restart`: an image's first action."""

    @abc.abstractmethod
    def step(
        self, carry: OnlineState, tau: Float[Array, " M"], x: Float[Array, "M n"]
    ) -> tuple[OnlineState, Float[Array, " out"]]:
        """`online_step`: the next control step's action."""

    @abc.abstractmethod
    def passes_on(self, carry: OnlineState) -> Array:
        """`online_memory`: what the next interval starts from."""

    @abc.abstractmethod
    def window(
        self,
        z_s: Float[Array, " e"],
        tau: Float[Array, " K"],
        x: Float[Array, "K n"],
        memory: Array | None,
    ) -> tuple[Float[Array, "T out"], Array]:
        """A window's T actions as the online form gives them, and its memory."""

    @abc.abstractmethod
    def window_loss(
        self,
        z_s: Float[Array, " e"],
        tau: Float[Array, " K"],
        x: Float[Array, "K n"],
        u: Array,
        key: Array | None,
    ) -> Scalar:
        """The policy's own behaviour-cloning loss of a window."""


def interval_policy(policy: AbstractPolicy) -> IntervalPolicy:
    if not isinstance(policy, IntervalPolicy):
        raise TypeError(
            f"{type(policy).__name__} is neither an IntervalPolicy nor a StepPolicy."
        )
    return policy


def embed(policy: AbstractPolicy, image: Array) -> Float[Array, " e"]:
    """z_s from raw pixels (uint8 or [0, 255] floats, H x W x C)."""
    return policy.encoder(policy.norm.image(image))


def embed_batch(
    policy: AbstractPolicy, images: Array, *, pooled: bool = False
) -> Float[Array, "B e"]:
    """z_s of a batch of raw images (B x H x W x C) in one batched encoder call,
    far cheaper on XLA:CPU than `embed` vmapped. `pooled`: the images were already
    average-pooled by the encoder's factor (`nn.pool_images`)."""
    return policy.encoder.batch(policy.norm.image(images), pooled=pooled)


def context(
    policy: IntervalPolicy,
    z_s: Float[Array, " e"],
    memory: Float[Array, " mem"] | None = None,
) -> Float[Array, " c"]:
    """What the interval's maps condition on: z_s, then the memory (zeros: none)."""
    m = policy.config.memory
    if not m:
        return z_s
    if memory is None:
        memory = jnp.zeros((m,), z_s.dtype)
    return jnp.concatenate([z_s, memory])


def start_interval(
    policy: IntervalPolicy, z_s: Array, x0: Array
) -> tuple[State, Array]:
    state = policy.initial_state(z_s, x0)
    X0 = jnp.concatenate([x0, jnp.zeros(1, x0.dtype)])
    return state, policy.readout(z_s, state, X0)


def advance(
    policy: IntervalPolicy,
    z_s: Float[Array, " e"],
    state: State,
    path: PiecewisePath,
    *,
    integrand: IntervalCost | None = None,
) -> tuple[State, Scalar, Float[Array, " out"]]:
    """Integrate over one interval's path; returns the new state, the integral of
    `integrand` against dtau over the interval (0 without one), and the output at
    the interval's end.

    The integral is the one the solver would give the augmented system
    (state, cost), d cost = integrand(u(s), tau(s)) dtau: the cost feeds nothing
    back, so each step adds h * sum_i b_i * g(stage i), from the stages the state's
    own step went through. Those readouts are made after the scan, all in one
    batched call, rather than one small call per stage inside it: in SB and MA-SB
    the readout is the whole network (the scan then carries only their filter
    state), in InFuser and NDP it is the decoder."""
    tab = stages(make_solver(policy.config.solver))
    sub = policy.config.substeps

    def vector_field(s, st, piece):
        X = path.piece_value(piece, s)
        dX = path.piece_derivative(piece, s)
        return policy.drift(z_s, st, X, dX)

    def one_step(st, inputs):
        piece, s0, s1 = inputs
        st1, at = explicit_step(tab, vector_field, s0, s1, st, piece)
        return st1, None if integrand is None else at

    knots = path.knots
    pieces = jnp.arange(knots.shape[0] - 1)
    frac = jnp.arange(sub + 1) / sub
    grid = knots[:-1, None] + frac[None, :] * jnp.diff(knots)[:, None]
    s0 = grid[:, :-1].reshape(-1)
    s1 = grid[:, 1:].reshape(-1)
    piece_ids = jnp.repeat(pieces, sub)
    state, kept = jax.lax.scan(one_step, state, (piece_ids, s0, s1))
    X_end = path.piece_value(pieces[-1], knots[-1])
    u_end = policy.readout(z_s, state, X_end)
    if integrand is None:
        return state, jnp.zeros(()), u_end
    h = s1 - s0
    times = s0[:, None] + h[:, None] * jnp.asarray(tab.c)[None, :]

    def density(st, piece, s):
        X = path.piece_value(piece, s)
        dX = path.piece_derivative(piece, s)
        return integrand(policy.readout(z_s, st, X), X[-1]) * dX[-1]

    # [steps, stages] from one vmap over both.
    g = jax.vmap(jax.vmap(density, in_axes=(0, None, 0)))(kept, piece_ids, times)
    return state, jnp.sum(h * (g @ jnp.asarray(tab.b))), u_end


def flow(
    policy: AbstractPolicy,
    image: Array,
    tau: Float[Array, " K"],
    x: Float[Array, "K n"],
    *,
    integrand: Integrand | None = None,
    memory: Float[Array, " mem"] | None = None,
) -> tuple[Float[Array, "T out"], Scalar]:
    """Outputs at the T action times of a window, and the integral of `integrand`
    over [0, T-1]. Raw high-rate samples in, raw outputs out. `memory`: what the
    previous interval passed on (`passed_memory`); none is an episode's start.

    The one entry point that checks the values of its window, inside the traced
    program: the others take windows that were checked where they were made
    (`Windows`, the controller's messages). A check in the program is a host
    callback, and a program with one is never kept in a persistent compilation
    cache, so the training step does without."""
    tau = eqx.error_if(
        tau,
        jnp.any(jnp.diff(tau) <= 0),
        "`tau` must be monotonically strictly increasing.",
    )
    x = eqx.error_if(
        x, ~jnp.all(jnp.isfinite(x)), "`x` must be finite (no NaN or inf)."
    )
    return flow_embedded(
        policy, embed(policy, image), tau, x, integrand=integrand, memory=memory
    )


def flow_embedded(
    policy: AbstractPolicy,
    z_s: Float[Array, " e"],
    tau: Float[Array, " K"],
    x: Float[Array, "K n"],
    *,
    integrand: Integrand | None = None,
    memory: Float[Array, " mem"] | None = None,
) -> tuple[Float[Array, "T out"], Scalar]:
    """`flow` from an image embedding (`embed`, `embed_batch`) instead of pixels."""
    outs, total, _ = flow_passing_memory(
        policy, z_s, tau, x, integrand=integrand, memory=memory
    )
    return outs, total


def passed_memory(
    policy: AbstractPolicy,
    z_s: Float[Array, " e"],
    tau: Float[Array, " K"],
    x: Float[Array, "K n"],
    *,
    memory: Float[Array, " mem"] | None = None,
) -> Float[Array, " mem"]:
    """The memory a window passes on to the interval after it: `Fusion.memory` of
    its latent at its last action."""
    return flow_passing_memory(policy, z_s, tau, x, memory=memory)[2]


def flow_passing_memory(
    policy: AbstractPolicy,
    z_s: Float[Array, " e"],
    tau: Float[Array, " K"],
    x: Float[Array, "K n"],
    *,
    integrand: Integrand | None = None,
    memory: Float[Array, " mem"] | None = None,
) -> tuple[Float[Array, "T out"], Scalar, Float[Array, " mem"]]:
    """`flow_embedded` and `passed_memory` of one window from one solve, for a
    chain of windows that both scores a window and passes its memory on (a
    policy without memory passes on nothing: an empty memory)."""
    if isinstance(policy, StepPolicy):
        if integrand is not None:
            raise TypeError(
                f"{type(policy).__name__} acts at control steps: it has no "
                "continuous-time output to integrate; its loss is its own."
            )
        outs, passed = policy.window(z_s, tau, x, memory)
        return outs, jnp.zeros(()), passed
    policy = interval_policy(policy)
    if memory is None:
        memory = jnp.zeros((policy.config.memory,), z_s.dtype)
    outs, total, latent = _run(policy, context(policy, z_s, memory), tau, x, integrand)
    return outs, total, policy.fusion.memory(latent, memory)


def _run(
    policy: IntervalPolicy,
    c: Float[Array, " c"],
    tau: Float[Array, " K"],
    x: Float[Array, "K n"],
    integrand: Integrand | None,
) -> tuple[Float[Array, "T out"], Scalar, Float[Array, " d"]]:
    """A window from its context: outputs, integral and the latent at its end."""
    cfg = policy.config
    if x.ndim != 2 or x.shape != (tau.shape[0], cfg.sensor_dim):
        raise ValueError(
            f"flow expects tau (K,) and x (K, {cfg.sensor_dim}), "
            f"got {tau.shape} and {x.shape}."
        )
    N = cfg.samples_per_step
    if (tau.shape[0] - 1) % N:
        raise ValueError(
            f"A window needs (T-1) * N + 1 samples for N={N}, got {tau.shape[0]}."
        )
    xn = policy.norm.x(x)
    state, u0 = start_interval(policy, c, xn[0])
    X_end = jnp.concatenate([xn[-1], tau[-1:]])
    if tau.shape[0] == 1:
        return u0[None], jnp.zeros(()), policy.latent(c, state, X_end)
    paths = window_paths(cfg.interpolation, tau, xn, N)

    def interval(carry, inputs):
        (st, total), (path, j) = carry, inputs
        g = None if integrand is None else lambda raw, t: integrand(raw, t, j)
        st, cost, u = advance(policy, c, st, path, integrand=g)
        return (st, total + cost), u

    steps = jnp.arange((tau.shape[0] - 1) // N)
    (state, total), us = jax.lax.scan(interval, (state, jnp.zeros(())), (paths, steps))
    outs = jnp.concatenate([u0[None], us], axis=0)
    return outs, total, policy.latent(c, state, X_end)
