"""ACT (Zhao et al. 2023): action chunking with a transformer and a CVAE.

At every control step the policy is queried on the newest image's embedding (the
shared ResNet encoder) with its age in control steps, and on the high-rate
samples of the last control step: N + 1 tokens ending at the query, each with its
time relative to the query. At an image's first step only the sample at the
image counts, since a training window holds nothing earlier. A query predicts the
next k actions. With a latent token z, a transformer encoder reads these tokens;
k learned queries cross-attend to it; a linear head gives each action.

Training follows ACT: L1 on the chunk's continuous actions (cross-entropy on a
binary gripper's two logits), over the actions the episode still has, plus
`kl_weight` times the KL of the CVAE posterior. The CVAE's own transformer reads
the query's sample and the expert's chunk, and the loss takes z from its
posterior. Deployed, z is the prior mean, 0. Every step's action is the temporal
ensemble of the chunks that cover it, or with `ensemble` None each chunk runs
whole before the next is taken.

What it carries from step to step is the pending part of every chunk so far:
weighted sums S [k, out] and weights W [k] of the actions each future step has
been given. A chunk taken at a step adds exp(m (o - k + 1)) times its o-th action
at offset o. Normalised, that is ACT's exp(-m i) with i = 0 the oldest chunk.
This buffer is the policy's memory across images: the runtime passes it on as it
passes an HCT policy's memory, so chunks taken before an image still count after.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, PRNGKeyArray, Scalar

from infuser.core.config import PolicyConfig
from infuser.core.nn import ImageEncoder
from infuser.core.normalise import Normaliser
from infuser.core.policies.base import OnlineState, StepPolicy

# Ages and token times are in control steps; scaled so a typical interval's
# values are order one.
TIME_SCALE = 10.0


def _per_token(f, h: Array) -> Array:
    return jax.vmap(f)(h)


class _EncoderLayer(eqx.Module):
    """Pre-norm self-attention and feed-forward."""

    attention: eqx.nn.MultiheadAttention
    feedforward: eqx.nn.MLP
    norms: tuple[eqx.nn.LayerNorm, eqx.nn.LayerNorm]

    def __init__(self, width: int, heads: int, ff: int, *, key: PRNGKeyArray):
        k1, k2 = jax.random.split(key)
        self.attention = eqx.nn.MultiheadAttention(heads, width, key=k1)
        self.feedforward = eqx.nn.MLP(width, width, ff, 1, jax.nn.relu, key=k2)
        self.norms = (eqx.nn.LayerNorm(width), eqx.nn.LayerNorm(width))

    def __call__(
        self, h: Float[Array, "L d"], valid: Bool[Array, " L"]
    ) -> Float[Array, "L d"]:
        a = _per_token(self.norms[0], h)
        mask = jnp.broadcast_to(valid[None, :], (h.shape[0], h.shape[0]))
        h = h + self.attention(a, a, a, mask=mask)
        return h + _per_token(self.feedforward, _per_token(self.norms[1], h))


class _DecoderLayer(eqx.Module):
    """Pre-norm self-attention of the action queries, cross-attention to the
    encoder's tokens, feed-forward."""

    own: eqx.nn.MultiheadAttention
    cross: eqx.nn.MultiheadAttention
    feedforward: eqx.nn.MLP
    norms: tuple[eqx.nn.LayerNorm, eqx.nn.LayerNorm, eqx.nn.LayerNorm]

    def __init__(self, width: int, heads: int, ff: int, *, key: PRNGKeyArray):
        k1, k2, k3 = jax.random.split(key, 3)
        self.own = eqx.nn.MultiheadAttention(heads, width, key=k1)
        self.cross = eqx.nn.MultiheadAttention(heads, width, key=k2)
        self.feedforward = eqx.nn.MLP(width, width, ff, 1, jax.nn.relu, key=k3)
        self.norms = tuple(eqx.nn.LayerNorm(width) for _ in range(3))  # type: ignore[assignment]

    def __call__(
        self,
        q: Float[Array, "k d"],
        memory: Float[Array, "L d"],
        valid: Bool[Array, " L"],
    ) -> Float[Array, "k d"]:
        a = _per_token(self.norms[0], q)
        q = q + self.own(a, a, a)
        a = _per_token(self.norms[1], q)
        mask = jnp.broadcast_to(valid[None, :], (q.shape[0], memory.shape[0]))
        q = q + self.cross(a, memory, memory, mask=mask)
        return q + _per_token(self.feedforward, _per_token(self.norms[2], q))


def _encode(layers, h: Array, valid: Array) -> Array:
    for layer in layers:
        h = layer(h, valid)
    return h


class ACT(StepPolicy):
    config: PolicyConfig = eqx.field(static=True)
    encoder: ImageEncoder
    norm: Normaliser
    image_in: eqx.nn.Linear
    sample_in: eqx.nn.Linear
    latent_in: eqx.nn.Linear
    positions: Float[Array, "L d"]
    layers: list[_EncoderLayer]
    queries: Float[Array, "k d"]
    decoder: list[_DecoderLayer]
    out_norm: eqx.nn.LayerNorm
    head: eqx.nn.Linear
    # The CVAE's encoder: [CLS, the query's sample, the chunk's actions].
    vae_cls: Float[Array, " d"]
    vae_sample: eqx.nn.Linear
    vae_action: eqx.nn.Linear
    vae_positions: Float[Array, "L2 d"]
    vae_layers: list[_EncoderLayer]
    vae_out: eqx.nn.Linear

    def __init__(self, cfg: PolicyConfig, norm: Normaliser, *, key: PRNGKeyArray):
        a = cfg.act
        d, n, k = a.width, cfg.sensor_dim, a.chunk
        m = cfg.action.dim
        keys = iter(jax.random.split(key, 16))
        self.config, self.norm = cfg, norm
        self.encoder = ImageEncoder(cfg.image_shape[2], cfg.encoder, key=next(keys))
        self.image_in = eqx.nn.Linear(cfg.encoder.embed + 1, d, key=next(keys))
        self.sample_in = eqx.nn.Linear(n + 1, d, key=next(keys))
        self.latent_in = eqx.nn.Linear(a.latent, d, key=next(keys))
        tokens = cfg.samples_per_step + 3  # latent, image, N + 1 samples
        self.positions = 0.02 * jax.random.normal(next(keys), (tokens, d))
        layer_keys = jax.random.split(next(keys), a.encoder_layers)
        self.layers = [
            _EncoderLayer(d, a.heads, a.feedforward, key=q) for q in layer_keys
        ]
        self.queries = 0.02 * jax.random.normal(next(keys), (k, d))
        dec_keys = jax.random.split(next(keys), a.decoder_layers)
        self.decoder = [
            _DecoderLayer(d, a.heads, a.feedforward, key=q) for q in dec_keys
        ]
        self.out_norm = eqx.nn.LayerNorm(d)
        self.head = eqx.nn.Linear(d, cfg.action.out_dim, key=next(keys))
        self.vae_cls = 0.02 * jax.random.normal(next(keys), (d,))
        self.vae_sample = eqx.nn.Linear(n, d, key=next(keys))
        self.vae_action = eqx.nn.Linear(m, d, key=next(keys))
        self.vae_positions = 0.02 * jax.random.normal(next(keys), (k + 2, d))
        vae_keys = jax.random.split(next(keys), a.vae_layers)
        self.vae_layers = [
            _EncoderLayer(d, a.heads, a.feedforward, key=q) for q in vae_keys
        ]
        self.vae_out = eqx.nn.Linear(d, 2 * a.latent, key=next(keys))

    # -- one query -------------------------------------------------------------

    def chunk(
        self,
        z_s: Float[Array, " e"],
        age: Scalar,
        xs: Float[Array, "N1 n"],
        ts: Float[Array, " N1"],
        valid: Bool[Array, " N1"],
        z: Float[Array, " latent"],
    ) -> Float[Array, "k out"]:
        """The raw chunk of one query: normalised samples `xs` at times `ts`
        relative to the query (the `valid` ones), the image `age` steps old."""
        image = self.image_in(jnp.concatenate([z_s, (age / TIME_SCALE)[None]]))
        samples = _per_token(
            self.sample_in, jnp.concatenate([xs, ts[:, None] / TIME_SCALE], axis=1)
        )
        h = jnp.concatenate([self.latent_in(z)[None], image[None], samples])
        h = h + self.positions
        valid = jnp.concatenate([jnp.ones(2, bool), valid])
        memory = _encode(self.layers, h, valid)
        q = self.queries
        for layer in self.decoder:
            q = layer(q, memory, valid)
        return _per_token(self.head, _per_token(self.out_norm, q))

    def posterior(
        self,
        x_now: Float[Array, " n"],
        target: Float[Array, "k m"],
        real: Bool[Array, " k"],
    ) -> tuple[Float[Array, " latent"], Float[Array, " latent"]]:
        """The CVAE posterior's mean and log-variance from the query's sample and
        the expert's chunk (its `real` actions)."""
        h = jnp.concatenate(
            [
                self.vae_cls[None],
                self.vae_sample(x_now)[None],
                _per_token(self.vae_action, target),
            ]
        )
        valid = jnp.concatenate([jnp.ones(2, bool), real])
        h = _encode(self.vae_layers, h + self.vae_positions, valid)
        mu, log_var = jnp.split(self.vae_out(h[0]), 2)
        return mu, log_var

    # -- the buffer of pending chunks ------------------------------------------

    @property
    def memory_width(self) -> int:
        k, out = self.config.act.chunk, self.config.action.out_dim
        return k * out + k + 1

    def _unpack(self, memory: Array | None, dtype) -> dict[str, Array]:
        k, out = self.config.act.chunk, self.config.action.out_dim
        if memory is None:
            memory = jnp.zeros((self.memory_width,), dtype)
        return {
            "S": memory[: k * out].reshape(k, out),
            "W": memory[k * out : k * out + k],
            "left": memory[-1],
        }

    def _take(
        self, buf: dict[str, Array], raw: Float[Array, "k out"]
    ) -> tuple[dict[str, Array], Float[Array, " out"]]:
        """Add a query's chunk to the buffer; the action now, and the buffer
        moved on one step."""
        k = self.config.act.chunk
        m = self.config.act.ensemble
        if m is None:
            # Plain chunks: a new chunk only once the last one has run out.
            fresh = buf["left"] <= 0
            S = jnp.where(fresh, raw, buf["S"])
            W = jnp.where(fresh, jnp.ones(k, raw.dtype), buf["W"])
            left = jnp.where(fresh, float(k), buf["left"])
        else:
            w = jnp.exp(m * (jnp.arange(k, dtype=raw.dtype) - (k - 1)))
            S, W, left = buf["S"] + w[:, None] * raw, buf["W"] + w, buf["left"]
        u = S[0] / W[0]
        moved = {
            "S": jnp.concatenate([S[1:], jnp.zeros_like(S[:1])]),
            "W": jnp.concatenate([W[1:], jnp.zeros_like(W[:1])]),
            "left": left - 1.0,
        }
        return moved, u

    # -- the online form and a window ------------------------------------------

    def restart(self, z_s, x0, memory):
        N = self.config.samples_per_step
        xn = self.norm.x(x0)
        xs = jnp.zeros((N + 1, xn.shape[0]), xn.dtype).at[-1].set(xn)
        valid = jnp.arange(N + 1) == N
        z = jnp.zeros((self.config.act.latent,), xn.dtype)
        raw = self.chunk(z_s, jnp.zeros(()), xs, jnp.zeros(N + 1), valid, z)
        incoming = (
            jnp.zeros((self.memory_width,), xn.dtype) if memory is None else memory
        )
        buf, u = self._take(self._unpack(incoming, xn.dtype), raw)
        return OnlineState(z_s, incoming, buf, jnp.zeros(()), xn), u

    def step(self, carry, tau, x):
        N = self.config.samples_per_step
        xn = self.norm.x(x)
        xs = jnp.concatenate([carry.last_x[None], xn])
        ts = jnp.concatenate([carry.last_tau[None], tau])
        have = xs.shape[0]
        if have >= N + 1:
            xs, ts, valid = xs[-(N + 1) :], ts[-(N + 1) :], jnp.ones(N + 1, bool)
        else:  # fewer samples than a control step holds: the rest masked
            pad = N + 1 - have
            xs = jnp.concatenate([jnp.zeros((pad, xs.shape[1]), xs.dtype), xs])
            ts = jnp.concatenate([jnp.full(pad, ts[0]), ts])
            valid = jnp.arange(N + 1) >= pad
        z = jnp.zeros((self.config.act.latent,), xn.dtype)
        raw = self.chunk(carry.z_s, tau[-1], xs, ts - tau[-1], valid, z)
        buf, u = self._take(carry.state, raw)
        return OnlineState(carry.z_s, carry.memory, buf, tau[-1], xn[-1]), u

    def passes_on(self, carry):
        s = carry.state
        return jnp.concatenate([s["S"].reshape(-1), s["W"], s["left"][None]])

    def window(self, z_s, tau, x, memory):
        N = self.config.samples_per_step
        carry, u0 = self.restart(z_s, x[0], memory)
        T = (tau.shape[0] - 1) // N + 1
        if T == 1:
            return u0[None], self.passes_on(carry)
        steps_tau = tau[1:].reshape(T - 1, N)
        steps_x = x[1:].reshape(T - 1, N, x.shape[1])

        def one(c, inputs):
            return self.step(c, *inputs)

        carry, us = jax.lax.scan(one, carry, (steps_tau, steps_x))
        return jnp.concatenate([u0[None], us]), self.passes_on(carry)

    # -- training --------------------------------------------------------------

    def window_loss(self, z_s, tau, x, u, key):
        cfg, a = self.config, self.config.act
        N, k, spec = cfg.samples_per_step, a.chunk, cfg.action
        T = (tau.shape[0] - 1) // N + 1
        if u.shape[0] != T + k - 1:
            raise ValueError(
                f"ACT's window loss needs the window's {T} actions and the "
                f"{k - 1} after it ({T + k - 1}); got {u.shape[0]}. Windows for "
                "ACT are made with `ahead = PolicyConfig.actions_ahead`."
            )
        # Actions past the episode's end are NaN: no target there.
        real_rows = jnp.all(jnp.isfinite(u), axis=1)
        target_all = self.norm.u(jnp.where(real_rows[:, None], u, 0.0))
        xn = self.norm.x(x)

        def query(j, qkey):
            idx = j * N - N + jnp.arange(N + 1)
            valid = idx >= 0
            idx = jnp.maximum(idx, 0)
            now = tau[j * N]
            target = jax.lax.dynamic_slice_in_dim(target_all, j, k)
            real = jax.lax.dynamic_slice_in_dim(real_rows, j, k)
            mu, log_var = self.posterior(xn[j * N], target, real)
            z = mu
            if key is not None:
                noise = jax.random.normal(qkey, mu.shape, mu.dtype)
                z = mu + jnp.exp(0.5 * log_var) * noise
            raw = self.chunk(z_s, now, xn[idx], tau[idx] - now, valid, z)
            each = jax.vmap(lambda r, t: _chunk_loss(r, t, spec))(raw, target)
            bc = jnp.sum(jnp.where(real, each, 0.0)) / jnp.maximum(jnp.sum(real), 1)
            kl = -0.5 * jnp.sum(1.0 + log_var - mu**2 - jnp.exp(log_var))
            return bc + a.kl_weight * kl

        if key is None:  # held out: z at its posterior mean
            per_query = jax.vmap(lambda j: query(j, None))(jnp.arange(T))
        else:
            per_query = jax.vmap(query)(jnp.arange(T), jax.random.split(key, T))
        return jnp.mean(per_query)

    def penalty(self) -> Array:
        return jnp.zeros(())


def _chunk_loss(raw: Array, target: Array, spec) -> Scalar:
    """ACT's L1 on continuous actions; a binary action's two logits against its
    label by cross-entropy, as in the HCT policies' loss."""
    mc = spec.continuous
    loss = jnp.sum(jnp.abs(raw[:mc] - target[:mc]))
    if spec.binary:
        logp = jax.nn.log_softmax(raw[mc:].reshape(spec.binary, 2), axis=-1)
        p1 = target[mc:]
        loss = loss - jnp.sum((1.0 - p1) * logp[:, 0] + p1 * logp[:, 1])
    return loss
