"""Causal control paths X(s) = [xhat(s), tau(s)] built one control interval at a time.

Each path is piecewise cubic in a solver time `s`. For "cubic" and "linear", s is tau.
For "rectilinear" (zero-order hold) the path first moves tau with x held, then moves x
with tau held, so s is a virtual time with s = 2 * tau at the samples: at every real
time the path has only seen samples up to that time, which gives truly continuous
causal control.

"cubic" is the paper's discretely-online scheme: a natural cubic spline through the
samples of one control interval only, so the action at the interval's end depends on
nothing later.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

# A kind is read from a policy's config, a string: the paths check it.
KINDS = ("cubic", "linear", "rectilinear")

_UNKNOWN = "Unknown interpolation {kind!r}; expected one of {kinds}."


class PiecewisePath(diffrax.AbstractPath):
    """A piecewise cubic path; piece i is sum_k coeffs[i, k] (s - knots[i])^k.

    Usable directly as a Diffrax control. `piece_value` / `piece_derivative` evaluate
    a known piece, which the policy solvers use so a solver step never straddles a
    kink.
    """

    knots: Float[Array, " P1"]
    coeffs: Float[Array, "P 4 C"]

    @property
    def t0(self):  # type: ignore[override]
        return self.knots[0]

    @property
    def t1(self):  # type: ignore[override]
        return self.knots[-1]

    def _index(self, s, left: bool):
        side = "left" if left else "right"
        i = jnp.searchsorted(self.knots, s, side=side) - 1
        return jnp.clip(i, 0, self.coeffs.shape[0] - 1)

    def piece_value(self, i, s) -> Float[Array, " C"]:
        f = s - self.knots[i]
        c = self.coeffs[i]
        return c[0] + f * (c[1] + f * (c[2] + f * c[3]))

    def piece_derivative(self, i, s) -> Float[Array, " C"]:
        f = s - self.knots[i]
        c = self.coeffs[i]
        return c[1] + f * (2 * c[2] + 3 * f * c[3])

    def evaluate(self, t0, t1=None, left: bool = True):
        if t1 is not None:
            return self.evaluate(t1, left=left) - self.evaluate(t0, left=left)
        return self.piece_value(self._index(t0, left), t0)

    def derivative(self, t, left: bool = True):
        return self.piece_derivative(self._index(t, left), t)


def _with_time(tau: Float[Array, " M"], x: Float[Array, "M n"]) -> Float[Array, "M n1"]:
    return jnp.concatenate([x, tau[:, None]], axis=1)


def _tridiagonal_solve(
    diag: Float[Array, " m"], off: Float[Array, " m-1"], rhs: Float[Array, "m C"]
) -> Float[Array, "m C"]:
    """Solve a symmetric, diagonally dominant tridiagonal system (Thomas algorithm).

    Unrolled at trace time: an interval has about ten samples, and a dozen fused
    multiply-adds cost far less on the control loop's path than a LAPACK call."""
    m = diag.shape[0]
    c: list[Array] = []
    d: list[Array] = []
    for i in range(m):
        denom = diag[i] if i == 0 else diag[i] - off[i - 1] * c[i - 1]
        if i < m - 1:
            c.append(off[i] / denom)
        prev = rhs[i] if i == 0 else rhs[i] - off[i - 1] * d[i - 1]
        d.append(prev / denom)
    out = [d[-1]]
    for i in range(m - 2, -1, -1):
        out.append(d[i] - c[i] * out[-1])
    return jnp.stack(out[::-1])


def _natural_cubic(
    tau: Float[Array, " M"], y: Float[Array, "M C"]
) -> Float[Array, "M-1 4 C"]:
    """Natural cubic spline coefficients through (tau_i, y_i), second derivative 0 at
    both ends."""
    h = jnp.diff(tau)
    slope = jnp.diff(y, axis=0) / h[:, None]
    m = tau.shape[0]
    if m == 2:
        second = jnp.zeros_like(y)
    else:
        inner = _tridiagonal_solve(
            2.0 * (h[:-1] + h[1:]), h[1:-1], 6.0 * (slope[1:] - slope[:-1])
        )
        zero = jnp.zeros_like(y[:1])
        second = jnp.concatenate([zero, inner, zero], axis=0)
    c0 = y[:-1]
    c1 = slope - h[:, None] * (2.0 * second[:-1] + second[1:]) / 6.0
    c2 = second[:-1] / 2.0
    c3 = (second[1:] - second[:-1]) / (6.0 * h[:, None])
    return jnp.stack([c0, c1, c2, c3], axis=1)


def _linear(tau: Float[Array, " M"], y: Float[Array, "M C"]) -> Float[Array, "M-1 4 C"]:
    slope = jnp.diff(y, axis=0) / jnp.diff(tau)[:, None]
    zero = jnp.zeros_like(slope)
    return jnp.stack([y[:-1], slope, zero, zero], axis=1)


def interval_path(
    kind: str, tau: Float[Array, " M"], x: Float[Array, "M n"]
) -> PiecewisePath:
    """The control path over one control interval from that interval's samples only
    (both end samples included)."""
    if kind not in KINDS:
        raise ValueError(_UNKNOWN.format(kind=kind, kinds=KINDS))
    if tau.ndim != 1 or x.ndim != 2 or x.shape[0] != tau.shape[0]:
        raise ValueError(
            f"interval_path expects tau (M,) and x (M, n), got {tau.shape}, {x.shape}."
        )
    if tau.shape[0] < 2:
        raise ValueError(f"An interval needs at least 2 samples, got {tau.shape[0]}.")
    y = _with_time(tau, x)
    if kind == "cubic":
        return PiecewisePath(knots=tau, coeffs=_natural_cubic(tau, y))
    if kind == "linear":
        return PiecewisePath(knots=tau, coeffs=_linear(tau, y))
    # Rectilinear: knots alternate "time moves" and "value moves" segments, each of
    # the real gap's length in virtual time, so s = 2 * tau at every sample.
    h = jnp.diff(tau)
    s0 = 2.0 * tau[0] + jnp.concatenate([jnp.zeros(1), jnp.cumsum(2.0 * h)])
    mids = s0[:-1] + h
    knots = jnp.stack([s0[:-1], mids], axis=1).reshape(-1)
    knots = jnp.concatenate([knots, s0[-1:]])
    dt = jnp.zeros_like(y[:-1]).at[:, -1].set(1.0)
    time_seg = jnp.stack([y[:-1], dt, jnp.zeros_like(dt), jnp.zeros_like(dt)], 1)
    held = y[:-1].at[:, -1].set(y[1:, -1])
    dx = (y[1:] - held) / h[:, None]
    value_seg = jnp.stack([held, dx, jnp.zeros_like(dx), jnp.zeros_like(dx)], 1)
    coeffs = jnp.stack([time_seg, value_seg], axis=1).reshape(-1, 4, y.shape[1])
    return PiecewisePath(knots=knots, coeffs=coeffs)


def window_paths(
    kind: str, tau: Float[Array, " K"], x: Float[Array, "K n"], N: int
) -> PiecewisePath:
    """Per-interval paths for a window, stacked along a leading interval axis.

    Interval j uses samples j*N ... (j+1)*N only, so the stack is causal at the
    control rate whatever the kind.
    """
    num = (tau.shape[0] - 1) // N
    if num * N + 1 != tau.shape[0]:
        raise ValueError(
            f"A window of {tau.shape[0]} samples is not (T-1) * N + 1 for N={N}."
        )
    idx = jnp.arange(num)[:, None] * N + jnp.arange(N + 1)[None, :]
    return eqx.filter_vmap(lambda t, v: interval_path(kind, t, v))(tau[idx], x[idx])
