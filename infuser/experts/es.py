"""Train an MLP expert by an evolution strategy (antithetic Gaussian perturbations,
centred-rank fitness, Adam), evaluating the whole population in lockstep."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from .. import envs
from .mlp_expert import WEIGHTS_DIR, MLPExpert, MLPShape, features, forward


def evaluate_population(
    env_name: str,
    shape: MLPShape,
    thetas: np.ndarray,
    seeds: list[int],
    pool: list,
    shaping_weight: float = 1.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fitness, return and success of every (theta, seed) pair, shape [P, S]."""
    P, S = thetas.shape[0], len(seeds)
    variable = env_name == "vbic"
    total = P * S
    while len(pool) < total:
        pool.append(envs.make(env_name, render=False))
    active = pool[:total]
    infos = [env.reset(seed=seeds[i % S])[1] for i, env in enumerate(active)]
    theta = np.repeat(thetas, S, axis=0)
    ret = np.zeros(total)
    shaping = np.zeros(total)
    caught = np.zeros(total, bool)
    alive = np.ones(total, bool)
    while alive.any():
        idx = np.flatnonzero(alive)
        x = np.stack([features(infos[i]["privileged"], variable) for i in idx])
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
    steps = envs.default_config(env_name).max_steps
    fitness = ret + shaping_weight * shaping / steps
    return fitness.reshape(P, S), ret.reshape(P, S), caught.reshape(P, S)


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
    init: np.ndarray | None = None,
    out: Path = WEIGHTS_DIR,
    log=print,
) -> MLPExpert:
    variable = env_name == "vbic"
    shape = MLPShape(inputs=10 if variable else 8)
    rng = np.random.default_rng(seed)
    theta = rng.normal(0, 1, shape.size) / np.sqrt(shape.inputs) * 0.5
    if init is not None:
        if init.shape != theta.shape:
            raise ValueError(f"init has shape {init.shape}, expected {theta.shape}.")
        theta = np.asarray(init, np.float64).copy()
    m = np.zeros_like(theta)
    v = np.zeros_like(theta)
    pool: list = []
    # Progress is judged on a fixed held-out set: each iteration's own seeds are
    # too few to tell a better policy from easier episodes.
    check_seeds = [10**9 + i for i in range(check_episodes)]
    best = (-np.inf, theta.copy())
    t0 = time.perf_counter()
    history = []
    for it in range(1, iterations + 1):
        half = population // 2
        eps = rng.normal(0, 1, (half, shape.size))
        thetas = np.concatenate([theta + sigma * eps, theta - sigma * eps])
        seeds = [int(s) for s in rng.integers(0, 2**31, episodes)]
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
            _, ret, caught = evaluate_population(
                env_name, shape, theta[None], check_seeds, pool
            )
            mean_ret, success = float(ret.mean()), float(caught.mean())
            if mean_ret > best[0]:
                best = (mean_ret, theta.copy())
            history.append({"iteration": it, "return": mean_ret, "success": success})
            log(
                f"{env_name} it {it}: held-out return {mean_ret:.2f}, "
                f"success {success:.2f}, {time.perf_counter() - t0:.0f}s"
            )
    expert = MLPExpert(env_name, shape, best[1])
    expert.save(
        out / f"{env_name}_expert",
        {
            "trainer": "antithetic ES, centred ranks, Adam",
            "iterations": iterations,
            "population": population,
            "episodes": episodes,
            "sigma": sigma,
            "lr": lr,
            "shaping": shaping,
            "seed": seed,
            "seconds": time.perf_counter() - t0,
            "held_out_return": best[0],
        },
    )
    (out / f"{env_name}_expert_history.json").write_text(json.dumps(history) + "\n")
    return expert


@dataclasses.dataclass(frozen=True)
class Stage:
    iterations: int
    sigma: float
    lr: float
    population: int
    episodes: int
    seed: int


# The schedules the shipped weights were trained with: broad exploration first, then
# smaller steps on more episodes per candidate once catches are common.
DEFAULT_STAGES: dict[str, tuple[Stage, ...]] = {
    "bic": (
        Stage(iterations=300, sigma=0.1, lr=0.03, population=32, episodes=6, seed=0),
        Stage(iterations=250, sigma=0.05, lr=0.01, population=48, episodes=8, seed=1),
        Stage(iterations=150, sigma=0.03, lr=0.005, population=48, episodes=12, seed=1),
        Stage(iterations=100, sigma=0.02, lr=0.003, population=48, episodes=16, seed=1),
    ),
    "vbic": (
        Stage(iterations=400, sigma=0.1, lr=0.03, population=32, episodes=6, seed=0),
        Stage(iterations=200, sigma=0.05, lr=0.01, population=48, episodes=8, seed=1),
        Stage(iterations=120, sigma=0.03, lr=0.005, population=48, episodes=12, seed=1),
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
    history = out / f"{env_name}_expert_history.json"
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
            init=theta,
            out=out,
            log=log,
        )
        theta = expert.theta
        combined.append({"stage": i + 1, "history": json.loads(history.read_text())})
    history.write_text(json.dumps(combined) + "\n")
    assert expert is not None
    return expert
