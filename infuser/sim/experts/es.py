"""Train an MLP expert by an evolution strategy (antithetic Gaussian perturbations,
centred-rank fitness, Adam), evaluating the whole population in lockstep."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from infuser.sim import envs
from infuser.sim import seeds as seed_ranges
from infuser.sim.experts.mlp_expert import (
    EXTRA_FEATURES,
    PARAMETER_COLUMNS,
    WEIGHTS_DIR,
    MLPExpert,
    MLPShape,
    base_inputs,
    drop_inputs,
    expert_name,
    feature_flags,
    features,
    forward,
    widen,
)


def evaluate_population(
    env_name: str,
    shape: MLPShape,
    thetas: np.ndarray,
    seeds: list[int],
    pool: list,
    shaping_weight: float = 1.0,
    max_envs: int = 384,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fitness, return and success of every (theta, seed) pair, shape [P, S].

    Pairs run in lockstep chunks of at most ``max_envs`` environments: vBiC
    environments each own a model copy, so the pool must stay bounded."""
    P, S = thetas.shape[0], len(seeds)
    theta = np.repeat(thetas, S, axis=0)
    all_seeds = [seeds[i % S] for i in range(P * S)]
    out = [np.zeros(P * S), np.zeros(P * S), np.zeros(P * S, bool)]
    for k in range(0, P * S, max_envs):
        part = slice(k, min(k + max_envs, P * S))
        res = _lockstep(env_name, shape, theta[part], all_seeds[part], pool)
        for o, r in zip(out, res, strict=True):
            o[part] = r
    ret, shaping, caught = out
    steps = envs.default_config(env_name).max_steps
    fitness = ret + shaping_weight * shaping / steps
    return fitness.reshape(P, S), ret.reshape(P, S), caught.reshape(P, S)


def _lockstep(
    env_name: str, shape: MLPShape, theta: np.ndarray, seeds: list[int], pool: list
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    total = len(seeds)
    variable, extended = feature_flags(env_name, shape.inputs)
    while len(pool) < total:
        pool.append(envs.make(env_name, render=False))
    active = pool[:total]
    infos = [env.reset(seed=s)[1] for env, s in zip(active, seeds, strict=True)]
    ret = np.zeros(total)
    shaping = np.zeros(total)
    caught = np.zeros(total, bool)
    alive = np.ones(total, bool)
    while alive.any():
        idx = np.flatnonzero(alive)
        x = np.stack(
            [features(infos[i]["privileged"], variable, extended) for i in idx]
        )
        acts = forward(shape, theta[idx], x)
        for j, i in enumerate(idx):
            _, r, term, trunc, info = active[i].step(acts[j])
            infos[i] = info
            ret[i] += r
            # Dense shaping: the ball's height above the cup's bottom (clipped at the
            # rim), which rises only by swinging the ball up: the catch is the rest.
            p = info["privileged"]
            rise = p["ball_pos"][1] - (p["cup_pos"][1] + 0.6 - 0.1)
            shaping[i] += np.clip(rise + 0.3, 0.0, 0.4)
            caught[i] |= r > 0
            if term or trunc:
                alive[i] = False
    return ret, shaping, caught


# Training episodes are drawn below the experts' held-out range and the ES progress
# check's, so no evaluation episode is ever trained on.
_TRAIN_SEEDS = seed_ranges.ES_TRAIN_BELOW


def _failing_seeds(
    env_name: str,
    shape: MLPShape,
    theta: np.ndarray,
    n: int,
    rng: np.random.Generator,
    pool: list,
) -> list[int]:
    """Fresh training episodes the current policy fails to catch in.

    At a few percent failures, random episodes carry almost no signal about the
    remaining hard starts; replaying them gives the gradient something to fix."""
    seeds = [int(s) for s in rng.integers(0, _TRAIN_SEEDS, n)]
    _, _, caught = evaluate_population(env_name, shape, theta[None], seeds, pool)
    return [s for s, c in zip(seeds, caught[0], strict=True) if not c]


def _centred_ranks(x: np.ndarray) -> np.ndarray:
    ranks = np.empty(x.size)
    ranks[np.argsort(x)] = np.arange(x.size)
    return ranks / (x.size - 1) - 0.5


def train_expert(
    env_name: str,
    *,
    iterations: int = 300,
    population: int = 32,
    episodes: int = 6,
    sigma: float = 0.1,
    lr: float = 0.03,
    seed: int = 0,
    check_every: int = 10,
    check_episodes: int = 64,
    shaping: float = 10.0,
    hard: int = 0,
    extended: bool = False,
    blind: bool = False,
    scan_every: int = 20,
    scan_episodes: int = 1000,
    init: np.ndarray | None = None,
    out: Path = WEIGHTS_DIR,
    log=print,
) -> MLPExpert:
    variable = env_name == "vbic" and not blind
    base = base_inputs(variable)
    shape = MLPShape(inputs=base + (EXTRA_FEATURES if extended else 0))
    name = expert_name(env_name, blind)
    rng = np.random.default_rng(seed)
    theta = rng.normal(0, 1, shape.size) / np.sqrt(shape.inputs) * 0.5
    seeing = MLPShape(inputs=shape.inputs + len(PARAMETER_COLUMNS))
    if init is not None and blind and init.shape == (seeing.size,):
        # From the privileged expert, its parameters held at their nominal values.
        init = drop_inputs(seeing, init, PARAMETER_COLUMNS)
    if init is not None and extended and init.shape == (MLPShape(base).size,):
        init = widen(MLPShape(base), init, shape.inputs)
    if init is not None:
        if init.shape != theta.shape:
            raise ValueError(f"init has shape {init.shape}, expected {theta.shape}.")
        theta = np.asarray(init, np.float64).copy()
    m = np.zeros_like(theta)
    v = np.zeros_like(theta)
    pool: list = []
    # Progress is judged on a fixed held-out set: each iteration's own seeds are
    # too few to tell a better policy from easier episodes.
    check_seeds = seed_ranges.seeds(seed_ranges.ES_CHECK, check_episodes)

    # Best by held-out success, then return: at a few percent failures the return
    # trades a missed catch against a few slower ones, and the catch comes first.
    def check(theta: np.ndarray) -> tuple[float, float]:
        _, ret, caught = evaluate_population(
            env_name, shape, theta[None], check_seeds, pool
        )
        return float(caught.mean()), float(ret.mean())

    def save(score: tuple[float, float], theta: np.ndarray, **extra) -> MLPExpert:
        expert = MLPExpert(env_name, shape, theta)
        success, ret = score
        expert.save(
            out / f"{name}_expert",
            {**meta, **extra, "held_out_success": success, "held_out_return": ret},
        )
        return expert

    best = ((-np.inf, -np.inf), theta.copy())
    if init is not None:
        # A warm start must not end worse than it began.
        best = (check(theta), theta.copy())
        log(f"{env_name} warm start: held-out success {best[0][0]:.2f}")
    meta = {
        "trainer": "antithetic ES, centred ranks, Adam",
        "iterations": iterations,
        "population": population,
        "episodes": episodes,
        "sigma": sigma,
        "lr": lr,
        "shaping": shaping,
        "hard": hard,
        "extended_features": extended,
        "blind": blind,
        "seed": seed,
        "check_episodes": check_episodes,
    }
    t0 = time.perf_counter()
    history = []
    hard_seeds: list[int] = []
    for it in range(1, iterations + 1):
        if hard and (it - 1) % scan_every == 0:
            hard_seeds = _failing_seeds(
                env_name, shape, theta, scan_episodes, rng, pool
            )
            log(f"{env_name} it {it}: {len(hard_seeds)}/{scan_episodes} scanned fail")
        half = population // 2
        eps = rng.normal(0, 1, (half, shape.size))
        thetas = np.concatenate([theta + sigma * eps, theta - sigma * eps])
        seeds = [int(s) for s in rng.integers(0, _TRAIN_SEEDS, episodes)]
        if hard_seeds:
            pick = rng.choice(len(hard_seeds), min(hard, len(hard_seeds)), False)
            seeds += [hard_seeds[i] for i in pick]
        fit, ret, caught = evaluate_population(
            env_name, shape, thetas, seeds, pool, shaping_weight=shaping
        )
        score = _centred_ranks(fit.mean(1))
        grad = (score[:half] - score[half:]) @ eps / (population * sigma)
        m = 0.9 * m + 0.1 * grad
        v = 0.999 * v + 0.001 * grad**2
        step = lr * (m / (1 - 0.9**it)) / (np.sqrt(v / (1 - 0.999**it)) + 1e-8)
        theta = theta + step - 0.0005 * lr * theta
        if it % check_every == 0 or it == iterations:
            success, mean_ret = check(theta)
            if (success, mean_ret) > best[0]:
                best = ((success, mean_ret), theta.copy())
                # Saved as it improves, so an interrupted run keeps its best.
                save(best[0], best[1], iteration=it)
            history.append({"iteration": it, "return": mean_ret, "success": success})
            log(
                f"{env_name} it {it}: held-out return {mean_ret:.2f}, "
                f"success {success:.2f}, {time.perf_counter() - t0:.0f}s"
            )
    expert = save(best[0], best[1], seconds=time.perf_counter() - t0)
    (out / f"{name}_expert_history.json").write_text(json.dumps(history) + "\n")
    return expert


@dataclasses.dataclass(frozen=True)
class Stage:
    iterations: int
    sigma: float
    lr: float
    population: int
    episodes: int
    seed: int
    hard: int = 0
    check_episodes: int = 64
    extended: bool = False
    blind: bool = False


# The schedules the shipped weights were trained with: broad exploration first, then
# smaller steps on more episodes per candidate once catches are common.
DEFAULT_STAGES: dict[str, tuple[Stage, ...]] = {
    "bic": (
        Stage(iterations=300, sigma=0.1, lr=0.03, population=32, episodes=6, seed=0),
        Stage(iterations=250, sigma=0.05, lr=0.01, population=48, episodes=8, seed=1),
        Stage(iterations=150, sigma=0.03, lr=0.005, population=48, episodes=12, seed=1),
        Stage(iterations=100, sigma=0.02, lr=0.003, population=48, episodes=16, seed=1),
        # Replaying starts the weights still fail on took held-out success from
        # 0.972 to 0.994; the shipped weights are this stage's iteration 60.
        Stage(
            iterations=60,
            sigma=0.02,
            lr=0.002,
            population=48,
            episodes=12,
            seed=2,
            hard=12,
            check_episodes=256,
        ),
    ),
    "vbic": (
        Stage(iterations=400, sigma=0.1, lr=0.03, population=32, episodes=6, seed=0),
        Stage(iterations=200, sigma=0.05, lr=0.01, population=48, episodes=8, seed=1),
        Stage(iterations=120, sigma=0.03, lr=0.005, population=48, episodes=12, seed=1),
        # Extended features (string direction, slack, rates) and hard-start replay
        # took held-out success from 0.916 to 0.952, then 0.970 with a 512-episode
        # check; the shipped weights are the last stage's iteration 40.
        Stage(
            iterations=200,
            sigma=0.03,
            lr=0.003,
            population=48,
            episodes=16,
            seed=5,
            hard=16,
            check_episodes=256,
            extended=True,
        ),
        Stage(
            iterations=90,
            sigma=0.02,
            lr=0.002,
            population=48,
            episodes=16,
            seed=6,
            hard=24,
            check_episodes=512,
            extended=True,
        ),
    ),
}


def train_staged(
    env_name: str,
    stages: tuple[Stage, ...] | None = None,
    *,
    out: Path = WEIGHTS_DIR,
    init: np.ndarray | None = None,
    log=print,
) -> MLPExpert:
    """Run the stages in order, each warm-started from the previous best."""
    stages = DEFAULT_STAGES[env_name] if stages is None else stages
    theta = init
    expert = None
    combined = []
    blind = {st.blind for st in stages}
    if len(blind) != 1:
        raise ValueError("All stages train the same expert: blind in all or none.")
    name = expert_name(env_name, blind.pop())
    history = out / f"{name}_expert_history.json"
    for i, st in enumerate(stages):
        log(f"{env_name} stage {i + 1}/{len(stages)}: {st}")
        expert = train_expert(
            env_name,
            iterations=st.iterations,
            population=st.population,
            episodes=st.episodes,
            sigma=st.sigma,
            lr=st.lr,
            seed=st.seed,
            hard=st.hard,
            check_episodes=st.check_episodes,
            extended=st.extended,
            blind=st.blind,
            init=theta,
            out=out,
            log=log,
        )
        theta = expert.theta
        combined.append({"stage": i + 1, "history": json.loads(history.read_text())})
    history.write_text(json.dumps(combined) + "\n")
    assert expert is not None
    return expert
