"""The perception ceiling of a task: behaviour cloning with perfect perception
(its closed-loop rollouts: `ceiling_rollouts`).

An MLP is trained by behaviour cloning on what the image shows, read exactly from
the simulator's privileged state at the time of the last image (Ball-in-Cup: the cup
and ball positions; Cloth-Covering: the block and the cloth's centre), together with
the high-rate samples of the last control interval and the control steps since that
image. It is then run closed loop. No image policy of the same observation can be
expected to do better, so its success and r_max are the figure the image-based
policies approach, and a low one says the task or its observation is the limit, not
the policy.

The recurrent ceiling (`CeilingConfig.recurrent`) puts a GRU under the same MLP and
trains it through whole episodes: it sees every input the episode has shown so far,
the most any policy with memory can know. Beside the feed-forward figure it says
how much of a task's gap memory across intervals could close (vBiC's ball mass and
string length are in no single interval, but the history can reveal them).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float

from infuser.core.actions import ActionSpec
from infuser.core.loss import pointwise_loss
from infuser.core.normalise import Normaliser
from infuser.core.streams import Episode
from infuser.sim.data.dataset import complete_indices, read_episode

# Privileged keys of what each environment's image shows.
IMAGE_SHOWS = {
    "bic": ("cup_pos", "ball_pos"),
    "vbic": ("cup_pos", "ball_pos"),
    "cc": ("block_pos", "cloth_centre"),
    "oscillator": ("goal", "position"),
}


@dataclasses.dataclass(frozen=True)
class CeilingConfig:
    width: int = 256
    layers: int = 3
    steps: int = 5000
    batch_size: int = 512
    lr: float = 1e-3
    # GRU width of the recurrent ceiling; 0: feed-forward. Recurrent training
    # takes `episode_batch` whole episodes a step in place of `batch_size` steps.
    recurrent: int = 0
    episode_batch: int = 16
    # Truncated training of the recurrent ceiling: segments of this many control
    # steps, each run from the state its first step last received (stored
    # state), `batch_size` steps a batch. 0: through whole episodes. It asks
    # whether a memory trained as a policy's memory is (one interval of gradient
    # from a stored state) can still learn what the whole-episode GRU learns.
    truncate: int = 0


def shown_keys(env: str) -> tuple[str, ...]:
    try:
        return IMAGE_SHOWS[env]
    except KeyError:
        raise ValueError(
            f"No perfect-perception features for {env!r}; have "
            f"{', '.join(sorted(IMAGE_SHOWS))}."
        ) from None


def shown_episodes(
    path: str, env: str
) -> Iterator[tuple[int, Episode, dict[str, np.ndarray]]]:
    """Each complete episode of the dataset with its privileged arrays, checked
    to hold what the environment's image shows."""
    keys = shown_keys(env)
    for i in complete_indices(path):
        ep, extras = read_episode(path, i)
        priv = extras["privileged"]
        missing = [k for k in keys if k not in priv]
        if missing:
            raise ValueError(f"Episode {i} of {path} has no privileged {missing}.")
        yield i, ep, priv


def features(
    shown: Sequence[np.ndarray],
    x_recent: np.ndarray,
    since_image: np.ndarray,
    previous: Sequence[np.ndarray] | None = None,
    has_previous: np.ndarray | None = None,
) -> np.ndarray:
    """[B, f] inputs: the shown positions, the last interval's N high-rate samples
    (flattened) and the control steps since the image; with `previous`, also what
    the image before it showed and whether there was one (the information a policy
    with memory can keep: two images give the velocity)."""
    B = len(since_image)
    parts = [np.asarray(s, np.float32).reshape(B, -1) for s in shown]
    parts.append(np.asarray(x_recent, np.float32).reshape(B, -1))
    parts.append(np.asarray(since_image, np.float32).reshape(-1, 1))
    if previous is not None:
        assert has_previous is not None
        parts += [np.asarray(s, np.float32).reshape(B, -1) for s in previous]
        parts.append(np.asarray(has_previous, np.float32).reshape(-1, 1))
    return np.concatenate(parts, axis=1)


def dataset_arrays(
    path: str, env: str, *, previous: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(inputs, stored actions, episode number) for every control step of every
    episode; `previous`: with the image before the last (see `features`)."""
    keys = shown_keys(env)
    xs, us, es = [], [], []
    for i, ep, priv in shown_episodes(path, env):
        K, N = ep.num_steps, ep.samples_per_step
        x = ep.sensor_values()
        steps = np.arange(K)
        img_steps = ep.image_steps()
        which = np.searchsorted(img_steps, steps, side="right") - 1
        last = img_steps[which]
        before = img_steps[np.maximum(which - 1, 0)]
        # Step k's last interval: samples (k-1)N+1 .. kN; at k = 0 the environment
        # sends N copies of the sample at rest.
        idx = np.maximum(steps[:, None] * N + np.arange(1 - N, 1)[None, :], 0)
        xs.append(
            features(
                [priv[k][last] for k in keys],
                x[idx],
                steps - last,
                [priv[k][before] for k in keys] if previous else None,
                which > 0,
            )
        )
        us.append(np.asarray(ep.actions.values, np.float32).reshape(K, -1))
        es.append(np.full(K, i))
    if not xs:
        raise ValueError(f"Dataset {path} has no complete episodes.")
    return np.concatenate(xs), np.concatenate(us), np.concatenate(es)


class _Net(eqx.Module):
    mlp: eqx.nn.MLP
    norm: Normaliser  # its x scales the inputs, its u the continuous actions

    def __call__(self, f: jax.Array) -> jax.Array:
        return self.mlp(self.norm.x(f))


class RecurrentCeiling(eqx.Module):
    """The MLP of `_Net` on the inputs and a GRU's state, which has taken in every
    input of the episode so far."""

    cell: eqx.nn.GRUCell
    mlp: eqx.nn.MLP
    norm: Normaliser

    def step(
        self, h: Float[Array, " H"], f: Float[Array, " f"]
    ) -> tuple[Float[Array, " H"], Float[Array, " out"]]:
        g = self.norm.x(f)
        h = self.cell(g, h)
        return h, self.mlp(jnp.concatenate([g, h]))

    def run(
        self, h: Float[Array, " H"], f: Float[Array, "K f"]
    ) -> tuple[Float[Array, "K H"], Float[Array, "K out"]]:
        """From state `h` over K steps: the state after each step, and the outputs."""

        def one(h, x):
            h, out = self.step(h, x)
            return h, (h, out)

        return jax.lax.scan(one, h, f)[1]


Ceiling = _Net | RecurrentCeiling


def episodes(
    f: np.ndarray, u: np.ndarray, episode: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-step rows (`dataset_arrays`, each episode's steps contiguous and in
    order) as zero-padded episodes [E, K, *] and the mask of real steps [E, K]."""
    starts = np.flatnonzero(np.r_[True, episode[1:] != episode[:-1]])
    if len(np.unique(episode)) != len(starts):
        raise ValueError("Each episode's rows must be contiguous.")
    lengths = np.diff(np.r_[starts, len(episode)])
    E, K = len(starts), int(lengths.max())
    F = np.zeros((E, K, f.shape[1]), np.float32)
    U = np.zeros((E, K, u.shape[1]), np.float32)
    mask = np.arange(K)[None, :] < lengths[:, None]
    F[mask], U[mask] = f, u
    return F, U, mask


def _loss(net: _Net, f, u, spec: ActionSpec):
    raw = jax.vmap(net)(f)
    target = net.norm.u(u)
    return jnp.mean(jax.vmap(lambda r, t: pointwise_loss(r, t, spec))(raw, target))


def _episode_loss(net: RecurrentCeiling, f, u, mask, spec: ActionSpec):
    """Mean loss over the real steps of [E, K] padded episodes: segments that
    start from zero state."""
    h0 = jnp.zeros((f.shape[0], net.cell.hidden_size), f.dtype)
    return _segment_loss(net, h0, f, u, mask, spec)[0]


def train_ceiling(
    f: np.ndarray,
    u: np.ndarray,
    spec: ActionSpec,
    cfg: CeilingConfig,
    *,
    seed: int,
    episode: np.ndarray | None = None,
) -> Ceiling:
    """Behaviour cloning on per-step rows; the recurrent ceiling also needs each
    row's `episode` (as `dataset_arrays` gives it) to train through episodes."""
    norm = Normaliser.fit_arrays(f, u, spec)
    k_cell, k_mlp = jax.random.split(jax.random.key(seed))
    H = cfg.recurrent
    mlp = eqx.nn.MLP(f.shape[1] + H, spec.out_dim, cfg.width, cfg.layers - 1, key=k_mlp)
    opt = optax.adam(optax.cosine_decay_schedule(cfg.lr, cfg.steps))
    net: Ceiling
    loss: Callable[..., jax.Array]
    if H:
        if episode is None:
            raise ValueError("The recurrent ceiling needs each row's episode.")
        net = RecurrentCeiling(eqx.nn.GRUCell(f.shape[1], H, key=k_cell), mlp, norm)
        data: tuple[np.ndarray, ...] = episodes(f, u, episode)
        if cfg.truncate:
            return _train_truncated(net, data, opt, spec, cfg, seed)
        loss, batch = _episode_loss, cfg.episode_batch
    else:
        net, data, loss, batch = _Net(mlp, norm), (f, u), _loss, cfg.batch_size
    state = opt.init(eqx.filter(net, eqx.is_array))

    @eqx.filter_jit
    def step(net, state, *b):
        grads = eqx.filter_grad(loss)(net, *b, spec)
        updates, state = opt.update(grads, state, eqx.filter(net, eqx.is_array))
        return eqx.apply_updates(net, updates), state

    rng = np.random.default_rng(seed)
    for _ in range(cfg.steps):
        idx = rng.integers(0, len(data[0]), batch)
        net, state = step(net, state, *(jnp.asarray(a[idx]) for a in data))
    return net


def _segment_loss(net: RecurrentCeiling, h0, f, u, mask, spec: ActionSpec):
    """Mean loss over the real steps of [B, L] segments run from states `h0`
    (constants: stored state), and the state after each step [B, L, H]."""

    hs, raw = jax.vmap(net.run)(jax.lax.stop_gradient(h0), f)
    target = net.norm.u(u)
    each = jax.vmap(jax.vmap(lambda r, t: pointwise_loss(r, t, spec)))(raw, target)
    loss = jnp.sum(jnp.where(mask, each, 0.0)) / jnp.maximum(jnp.sum(mask), 1)
    return loss, hs


def _train_truncated(
    net: RecurrentCeiling,
    data: tuple[np.ndarray, ...],
    opt: optax.GradientTransformation,
    spec: ActionSpec,
    cfg: CeilingConfig,
    seed: int,
) -> RecurrentCeiling:
    F, U, mask = data
    E, K = mask.shape
    L, H = cfg.truncate, cfg.recurrent
    lengths = mask.sum(axis=1)
    # The state each step of each episode last received; zero at every start.
    stored = np.zeros((E, K + 1, H), np.float32)
    state = opt.init(eqx.filter(net, eqx.is_array))

    @eqx.filter_jit
    def step(net, state, h0, f, u, m):
        (_, hs), grads = eqx.filter_value_and_grad(_segment_loss, has_aux=True)(
            net, h0, f, u, m, spec
        )
        updates, state = opt.update(grads, state, eqx.filter(net, eqx.is_array))
        return eqx.apply_updates(net, updates), state, hs

    rng = np.random.default_rng(seed)
    B = max(1, cfg.batch_size // L)
    for _ in range(cfg.steps):
        e = rng.integers(0, E, B)
        start = (rng.random(B) * lengths[e]).astype(np.int64)
        steps = start[:, None] + np.arange(L)[None, :]
        real = steps < lengths[e][:, None]
        at = np.minimum(steps, K - 1)
        net, state, hs = step(
            net,
            state,
            jnp.asarray(stored[e, start]),
            jnp.asarray(F[e[:, None], at]),
            jnp.asarray(U[e[:, None], at]),
            jnp.asarray(real),
        )
        # What each next step receives, for the segments that start there later.
        nb, j = np.nonzero(real)
        stored[e[nb], steps[nb, j] + 1] = np.asarray(hs)[nb, j]
    return net


_jitted_loss = eqx.filter_jit(_loss)
_jitted_episode_loss = eqx.filter_jit(_episode_loss)


def bc_loss(
    net: Ceiling,
    f: np.ndarray,
    u: np.ndarray,
    spec: ActionSpec,
    episode: np.ndarray | None = None,
) -> float:
    """The behaviour-cloning loss of `net` on (inputs, stored actions): beside the
    closed-loop score, a low loss with a low score says the net imitates the data
    by a shortcut that fails once its own actions make the inputs."""
    if isinstance(net, RecurrentCeiling):
        if episode is None:
            raise ValueError("The recurrent ceiling's loss needs each row's episode.")
        F, U, mask = (jnp.asarray(a) for a in episodes(f, u, episode))
        return float(_jitted_episode_loss(net, F, U, mask, spec))
    return float(_jitted_loss(net, jnp.asarray(f), jnp.asarray(u), spec))
