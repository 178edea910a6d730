"""Forward kinematics of the serial chain as one compiled loop on the CPU.

Why: the torch path is a dozen small tensor operations per frame, and the solver calls it on every
sampling pass (to screen draws) and every exact check (to place the link meshes); for the 16-256
rows it sees, dispatch costs more than the arithmetic. The loop is cached on disk by numba. The
refinement kernel (`ik/kernel.py`) reads the same chain arrays.
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Callable
from dataclasses import dataclass

import numba
import numpy as np
import torch


@dataclass(frozen=True)
class ChainArrays:
    """The serial chain base→tip: per frame a static offset, a unit axis (zeros when fixed) and the
    joint it turns (-1 when fixed); and the joint limits."""

    offsets: np.ndarray  # (F, 4, 4)
    axes: np.ndarray  # (F, 3)
    joint: np.ndarray  # (F,) int64
    lower: np.ndarray  # (dof,)
    upper: np.ndarray  # (dof,)


def as_f64(t: torch.Tensor) -> np.ndarray:
    """A CPU tensor as a contiguous float64 array (a view when it already is one)."""
    return np.ascontiguousarray(t.detach().to("cpu", torch.float64).numpy())


_built: dict[int, tuple[weakref.ref, object]] = {}


def cached(owner: object, build: Callable[[object], object]) -> object:
    """`build(owner)`, kept while `owner` lives (robots, sphere models and fields are built once, read every step)."""
    key = id(owner)
    hit = _built.get(key)
    if hit is not None and hit[0]() is owner:
        return hit[1]
    value = build(owner)
    _built[key] = (weakref.ref(owner), value)
    weakref.finalize(owner, _built.pop, key, None)
    return value


def chain_arrays(robot) -> ChainArrays:
    """`RobotModel`'s frames as the kernels read them."""
    frames = robot.frames
    offsets = np.stack([as_f64(offset) for offset, _, _ in frames])
    axes = np.stack([as_f64(axis) if axis is not None else np.zeros(3) for _, axis, _ in frames])
    joint = np.array([j for _, _, j in frames], dtype=np.int64)  # -1 for a fixed joint
    return ChainArrays(offsets, axes, joint, as_f64(robot.lower), as_f64(robot.upper))


def chain_of(robot) -> ChainArrays:
    return cached(robot, chain_arrays)


def frame_poses(chain: ChainArrays, q: np.ndarray) -> np.ndarray:
    """(B, dof) float64 → (B, F, 4, 4) float64: each frame's pose in the base frame, the tip last."""
    out = np.empty((q.shape[0], chain.offsets.shape[0], 4, 4))
    _frame_poses(np.ascontiguousarray(q, dtype=np.float64), chain.offsets, chain.axes, chain.joint, out)
    return out


# Inlined into the loops that call it (here and the refinement kernel): a call that passes arrays
# costs a reference count per array.
@numba.njit(cache=True, nogil=True, inline="always")
def walk_chain(q, b, offsets, axes, joint, t, links, origins, world_axes, m, rot):
    """Row `b` of `q` down the chain: each frame's pose into `links` (F, 4, 4), the tip's left in `t`,
    and each moving joint's world origin and axis into `origins`, `world_axes` (dof, 3), which the
    Jacobian's columns need. `m` (4, 4) and `rot` (3, 3) are scratch space."""
    for i in range(4):
        for j in range(4):
            t[i, j] = 1.0 if i == j else 0.0
    for f in range(offsets.shape[0]):
        for i in range(3):  # m <- t @ offset (the last row stays 0 0 0 1)
            for j in range(4):
                m[i, j] = t[i, 0] * offsets[f, 0, j] + t[i, 1] * offsets[f, 1, j] + t[i, 2] * offsets[f, 2, j] + (
                    t[i, 3] if j == 3 else 0.0)
        jn = joint[f]
        if jn >= 0:  # then the joint's rotation, R = I + sin K + (1 - cos) K^2 (Rodrigues), K the axis' cross matrix
            k0, k1, k2 = axes[f, 0], axes[f, 1], axes[f, 2]
            for i in range(3):
                origins[jn, i] = m[i, 3]
                world_axes[jn, i] = m[i, 0] * k0 + m[i, 1] * k1 + m[i, 2] * k2
            s, c1 = math.sin(q[b, jn]), 1.0 - math.cos(q[b, jn])
            rot[0, 0] = 1.0 - c1 * (k1 * k1 + k2 * k2)
            rot[0, 1] = -s * k2 + c1 * k0 * k1
            rot[0, 2] = s * k1 + c1 * k0 * k2
            rot[1, 0] = s * k2 + c1 * k0 * k1
            rot[1, 1] = 1.0 - c1 * (k0 * k0 + k2 * k2)
            rot[1, 2] = -s * k0 + c1 * k1 * k2
            rot[2, 0] = -s * k1 + c1 * k0 * k2
            rot[2, 1] = s * k0 + c1 * k1 * k2
            rot[2, 2] = 1.0 - c1 * (k0 * k0 + k1 * k1)
            for i in range(3):
                for j in range(3):
                    t[i, j] = m[i, 0] * rot[0, j] + m[i, 1] * rot[1, j] + m[i, 2] * rot[2, j]
                t[i, 3] = m[i, 3]
        else:
            for i in range(3):
                for j in range(4):
                    t[i, j] = m[i, j]
        for i in range(4):
            for j in range(4):
                links[f, i, j] = t[i, j]


@numba.njit(cache=True, nogil=True)
def _frame_poses(q, offsets, axes, joint, out):
    dof = q.shape[1]
    t, m, rot = np.empty((4, 4)), np.empty((4, 4)), np.empty((3, 3))
    origins, world_axes = np.empty((dof, 3)), np.empty((dof, 3))
    for b in range(q.shape[0]):
        walk_chain(q, b, offsets, axes, joint, t, out[b], origins, world_axes, m, rot)


def _compile() -> None:
    """Compile (or load from the on-disk cache) at import, not inside a request's budget."""
    frame_poses(ChainArrays(np.eye(4)[None].repeat(2, axis=0), np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 0.0]]), np.array([0, -1]),
                            np.array([-1.0]), np.array([1.0])), np.zeros((1, 1)))


_compile()
