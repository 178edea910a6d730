"""Rotation math for full-pose IK: parsing orientations, the SO(3) log map, the 6-D representation.

Parsing goes through scipy's `Rotation` (quaternion conventions are easy to get subtly wrong by
hand); the hot-path maths (log map, rotation errors) is batched torch.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from mace_ros.errors import InvalidInputError

# Below this angle the log map uses its Taylor series; within this of pi, the symmetric-part formula.
_SMALL = 1e-4
_NEAR_PI = 0.1


def as_rotation_matrix(orientation: torch.Tensor | np.ndarray, dtype: torch.dtype = torch.float32,
                       device: str | torch.device = "cpu") -> torch.Tensor:
    """A unit quaternion (x, y, z, w) or a 3x3 rotation matrix → (3, 3) tensor.

    A non-unit quaternion is normalised (as MoveIt does); one that cannot be (zero, NaN, inf) and a
    matrix that is not a rotation (not orthonormal to 1e-3, or a reflection) raise InvalidInputError.
    """
    value = np.asarray(orientation.detach().cpu() if isinstance(orientation, torch.Tensor) else orientation, dtype=np.float64)
    if value.shape == (4,):
        matrices, why = quaternion_matrices(value[None], dtype, device)
        if why[0]:
            raise InvalidInputError(why[0])
        return matrices[0]
    if not np.isfinite(value).all():
        raise InvalidInputError(f"orientation contains NaN or inf: {value.tolist()}")
    if value.shape == (3, 3):
        if np.abs(value @ value.T - np.eye(3)).max() > 1e-3 or np.linalg.det(value) < 0:
            raise InvalidInputError(f"orientation matrix is not a rotation: {value.tolist()}")
        matrix = Rotation.from_matrix(value).as_matrix()  # re-orthonormalised
    else:
        raise InvalidInputError(f"orientation must be a quaternion (x, y, z, w) or a 3x3 matrix, got shape {value.shape}")
    return torch.as_tensor(matrix, dtype=dtype, device=device)


def quaternion_matrices(quaternions: np.ndarray, dtype: torch.dtype = torch.float32,
                        device: str | torch.device = "cpu") -> tuple[torch.Tensor, list[str]]:
    """(N, 4) quaternions (x, y, z, w) → (N, 3, 3) rotations in one SciPy call (one call per quaternion
    cost ~40 µs, most of reading a 1,000-goal batch), and per row "" or why it is not one (NaN or inf,
    zero length; that row's matrix is the identity). Non-unit quaternions are normalised, as MoveIt does."""
    value = np.asarray(quaternions, dtype=np.float64).reshape(-1, 4)
    finite = np.isfinite(value).all(axis=1)
    norms = np.linalg.norm(np.where(finite[:, None], value, 0.0), axis=1)
    usable = finite & (norms > 1e-9)
    unit = np.where(usable[:, None], value / np.where(usable, norms, 1.0)[:, None], [0.0, 0.0, 0.0, 1.0])
    why = ["" if ok else f"orientation contains NaN or inf: {row.tolist()}" if not fin else
           f"orientation quaternion {row.tolist()} cannot be normalised (zero length)"
           for ok, fin, row in zip(usable, finite, value)]
    matrices = Rotation.from_quat(unit).as_matrix() if len(unit) else np.empty((0, 3, 3))
    return torch.as_tensor(matrices, dtype=dtype, device=device), why


def as_quaternion(rotation: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotations → (..., 4) unit quaternions (x, y, z, w), w >= 0; for reporting answers."""
    flat = rotation.detach().cpu().double().reshape(-1, 3, 3).numpy()
    quat = Rotation.from_matrix(flat).as_quat(canonical=True)
    return torch.as_tensor(quat, dtype=rotation.dtype).reshape(*rotation.shape[:-2], 4)


def _vee(m: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) → (..., 3): the vector of the skew-symmetric part's entries (m32 - m23, ...)."""
    return torch.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], dim=-1)


def so3_log(rotation: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotations → (..., 3) rotation vectors (axis x angle, angle in [0, pi]).

    Three regimes, as robust IK libraries (mink, pytorch_kinematics) handle them: the skew part over
    2 sin(angle) in general, its Taylor series near the identity, and near pi (where sin vanishes and
    the skew part carries no axis) the axis from the symmetric part, signed by the skew part.
    """
    trace = rotation[..., 0, 0] + rotation[..., 1, 1] + rotation[..., 2, 2]
    cos = ((trace - 1) / 2).clamp(-1.0, 1.0)
    skew = _vee(rotation)  # 2 sin(angle) axis
    angle = torch.atan2(skew.norm(dim=-1) / 2, cos)
    sin = torch.sin(angle)
    # General and near-identity: skew * angle / (2 sin), with angle / sin ~ 1 + angle^2 / 6.
    scale = torch.where(angle < _SMALL, 0.5 + angle.square() / 12, angle / (2 * sin).clamp(min=1e-12))
    general = skew * scale.unsqueeze(-1)
    near = angle > math.pi - _NEAR_PI
    if not bool(near.any()):  # the usual case in refinement: skip the half-turn branch
        return general
    # Near pi: (R + R^T)/2 - cos I = (1 - cos) a a^T; its largest diagonal gives a well-scaled column.
    sym = (rotation + rotation.transpose(-1, -2)) / 2 - cos[..., None, None] * torch.eye(3, dtype=rotation.dtype, device=rotation.device)
    column = torch.diagonal(sym, dim1=-2, dim2=-1).argmax(dim=-1)
    axis = torch.gather(sym, -1, column[..., None, None].expand(*sym.shape[:-1], 1)).squeeze(-1)
    axis = axis / axis.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    sign = torch.where((axis * skew).sum(dim=-1, keepdim=True) < 0, -1.0, 1.0).to(rotation.dtype)
    near_pi = (sign * axis) * angle.unsqueeze(-1)
    return torch.where(near.unsqueeze(-1), near_pi, general)


def rotation_error(target: torch.Tensor, rotation: torch.Tensor) -> torch.Tensor:
    """log(R_target R^T): (..., 3) world-frame rotation vector that turns `rotation` into `target`.

    It is the angular velocity (in the base frame) that closes the error in unit time, so it pairs
    with the angular rows of the geometric Jacobian; its norm is the angle between the two.
    """
    return so3_log(target @ rotation.transpose(-1, -2))


def six_d(rotation: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) → (..., 6): the first two columns, a continuous representation (Zhou et al., 2019)
    where quaternions have a double cover and Euler angles jump."""
    return torch.cat([rotation[..., :, 0], rotation[..., :, 1]], dim=-1)
