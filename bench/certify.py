"""Certify that a goal has a valid answer, with no code shared with the pipeline it will judge.

Two methods, both on Pinocchio's kinematics and judged by the oracle (limits, tip error, zero-padding
collisions on the official meshes); a goal either certifies is solvable, and the witness proves it.
- `certify`, goal first: the classic method of KDL and TRAC-IK, damped-least-squares position IK
  restarted from uniform random seeds, with a long budget.
- `walk_into_region`, witness first: for scenes so tight that random restarts converge only into the
  obstacles (a long tunnel), a random walk over the collision-free configurations is led into the goal
  region by subset simulation, and the goals are the tips of where it ends.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from bench.oracle import Oracle


@dataclass(frozen=True)
class CertifyConfig:
    max_restarts: int = 3000
    budget_s: float = 4.0
    iterations: int = 200  # DLS steps per restart at most
    damping: float = 0.02  # λ of (J Jᵀ + λ² I): keeps steps bounded near singularities
    max_step: float = 0.3  # radians, largest joint-space step
    converge_tol: float = 2e-5  # metres: a witness sits far inside any tolerance it is judged by
    stall_steps: int = 25  # restart when the error has not improved by 1 % for this many steps


@dataclass(frozen=True)
class Certificate:
    witness: np.ndarray | None  # (7,) oracle-valid configuration, or None
    restarts: int
    seconds: float


def _descend(oracle: Oracle, q: np.ndarray, target: np.ndarray, config: CertifyConfig) -> np.ndarray | None:
    """DLS from q, clamped to the limits; the converged configuration or None if it stalls."""
    best, since_best = np.inf, 0
    eye = np.eye(3) * config.damping**2
    for _ in range(config.iterations):
        tip, jac = oracle.position_jacobian(q)
        error = target - tip
        norm = float(np.linalg.norm(error))
        if norm < config.converge_tol:
            return q
        if norm < 0.99 * best:
            best, since_best = norm, 0
        else:
            since_best += 1
            if since_best > config.stall_steps:
                return None
        step = jac.T @ np.linalg.solve(jac @ jac.T + eye, error)
        size = float(np.linalg.norm(step))
        if size > config.max_step:
            step *= config.max_step / size
        q = np.clip(q + step, oracle.lower, oracle.upper)
    return None


def certify(oracle: Oracle, target: np.ndarray, rng: np.random.Generator, config: CertifyConfig = CertifyConfig()) -> Certificate:
    """Random restarts until one converges to an oracle-valid configuration or the budget runs out."""
    target = np.asarray(target, dtype=float)
    start = time.perf_counter()
    restarts = 0
    while restarts < config.max_restarts and time.perf_counter() - start < config.budget_s:
        restarts += 1
        q = _descend(oracle, rng.uniform(oracle.lower, oracle.upper), target, config)
        if q is not None and oracle.valid_one(q, target, tol=config.converge_tol):
            return Certificate(q, restarts, time.perf_counter() - start)
    return Certificate(None, restarts, time.perf_counter() - start)


@dataclass(frozen=True)
class WalkConfig:
    population: int = 400  # configurations carried from level to level
    keep: float = 0.1  # share of the population, closest to the region, that seeds the next level
    steps: int = 10  # proposals per configuration and level
    sigma: float = 0.15  # radians: the first proposals' standard deviation, adapted per level
    target_acceptance: float = 0.25  # the adaptation aims the proposals' acceptance here
    mix_steps: int = 100  # proposals per configuration once inside the region, to spread the witnesses
    max_levels: int = 60
    stall_levels: int = 10  # give up when the threshold has not fallen by 1 mm in this many levels


def region_distance(points: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """(..., 3) → (...,): distance to the box [low, high], zero inside it."""
    return np.linalg.norm(np.maximum(0.0, np.maximum(low - points, points - high)), axis=-1)


def walk_into_region(oracle: Oracle, low, high, rng: np.random.Generator,
                     config: WalkConfig = WalkConfig()) -> np.ndarray | None:
    """Oracle-valid configurations with their tips in the box [low, high], or None where the walk stalls.

    Subset simulation: start from uniform collision-free configurations; at each level, the `keep` share
    closest to the box sets a distance threshold, and Metropolis walks from them (Gaussian proposals,
    accepted when within the limits, collision-free and within the threshold) repopulate it. The
    threshold falls to zero, then the walks mix inside the box. The proposal is symmetric and the
    target uniform on the allowed set, so the ends are spread over the collision-free configurations
    that reach the box, not over one converged basin.
    """
    low, high = np.asarray(low, dtype=float), np.asarray(high, dtype=float)
    n, dof = config.population, len(oracle.lower)
    states: list[np.ndarray] = []
    while len(states) < n:
        states += [q for q in rng.uniform(oracle.lower, oracle.upper, size=(n, dof)) if not oracle.collides(q)]
    population = np.array(states[:n])
    distance = region_distance(oracle.fk(population), low, high)
    sigma = config.sigma

    def walk(q: np.ndarray, d: float, threshold: float, steps: int) -> tuple[np.ndarray, float, int]:
        accepted = 0
        for _ in range(steps):
            proposal = q + rng.normal(0.0, sigma, dof)
            if np.any(proposal < oracle.lower) or np.any(proposal > oracle.upper):
                continue
            reach = float(region_distance(oracle.fk(proposal), low, high))
            if reach > threshold or oracle.collides(proposal):
                continue
            q, d, accepted = proposal, reach, accepted + 1
        return q, d, accepted

    history: list[float] = []
    for _ in range(config.max_levels):
        order = np.argsort(distance)
        threshold = max(0.0, float(distance[order[int(config.keep * n)]]))
        seeds = order[: int(config.keep * n)] if threshold > 0 else np.flatnonzero(distance <= 0)
        per_seed = int(np.ceil(n / len(seeds)))
        walked, reached, accepted = [], [], 0
        for i in seeds:
            q, d = population[i], float(distance[i])
            for _ in range(per_seed):
                q, d, a = walk(q, d, threshold, config.steps)
                walked.append(q)
                reached.append(d)
                accepted += a
        population, distance = np.array(walked[:n]), np.array(reached[:n])
        rate = accepted / (len(seeds) * per_seed * config.steps)
        sigma = float(np.clip(sigma * np.exp(rate - config.target_acceptance), 0.005, 0.5))
        if threshold == 0.0:
            for i in range(n):
                population[i], distance[i], _ = walk(population[i], float(distance[i]), 0.0, config.mix_steps)
            return population
        history.append(threshold)
        if len(history) > config.stall_levels and history[-config.stall_levels - 1] - threshold < 1e-3:
            return None
    return None
