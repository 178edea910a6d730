"""Certify that a goal has a valid answer, with no code shared with the pipeline it will judge.

The method is the classic one of KDL and TRAC-IK: damped-least-squares position IK restarted from
uniform random seeds, here with Pinocchio's kinematics and a long budget, and every converged
candidate judged by the oracle (limits, tip error, zero-padding collisions on the official meshes).
A goal it certifies is solvable; the witness it returns proves it.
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
