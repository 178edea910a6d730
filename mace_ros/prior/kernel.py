"""The prior's sampling pass as one compiled loop on the CPU: the twin of `AutoregressiveGMM.sample`'s
torch path.

Why: a pass is seven joints, each a six-layer net and a truncated-mixture draw, some three hundred
small torch operations; for the few dozen rows a request draws their dispatch costs more than the
matmuls (4.8 ms for 16 rows, 9.1 ms for 128, measured by `bench speed`). Here each joint's net is one
compiled call (its matmuls stay BLAS calls, numba's `np.dot`; the layers and the mixture between them
one loop over the rows). The normal CDF and its inverse are SciPy's (Cephes, as torch's are). The uniforms come from the caller's torch generator
in the torch path's order, so both paths draw the same samples from the same seed (to float32
rounding: the two BLAS libraries sum in different orders).
"""

from __future__ import annotations

import ctypes
import glob
import os
from dataclasses import dataclass, replace

import numba
import numpy as np
import scipy
import torch
from scipy.special import ndtr, ndtri


def _single_threaded_blas() -> None:
    """Run SciPy's OpenBLAS (numba's `np.dot` calls it) on the calling thread only. The kernel's matmuls
    are small, and OpenBLAS's own worker threads spin between them: on a busy 2-core machine that made a
    compiled pass twice as slow as torch's; single-threaded it is 2x faster. Torch has BLAS of its own."""
    libs = os.path.join(os.path.dirname(os.path.dirname(scipy.__file__)), "scipy.libs")
    for path in glob.glob(os.path.join(libs, "libscipy_openblas*.so")):
        setter = getattr(ctypes.CDLL(path), "scipy_openblas_set_num_threads", None)
        if setter is not None:
            setter(1)


_single_threaded_blas()


@dataclass(frozen=True)
class NetArrays:
    """A frozen prior's nets and mixture constants as the kernel reads them (float32 like the torch path)."""

    w_in: np.ndarray  # (dof, in, h)
    b_in: np.ndarray  # (dof, h)
    w_hidden: np.ndarray  # (layers, dof, h, h)
    b_hidden: np.ndarray  # (layers, dof, h)
    w_out: np.ndarray  # (dof, h, 3K)
    b_out: np.ndarray  # (dof, 3K)
    centre: np.ndarray  # (dof,) float32
    half: np.ndarray  # (dof,) float32
    lower: np.ndarray  # (dof,) float64
    upper: np.ndarray  # (dof,) float64
    components: int
    mean_range: np.float32
    min_std: np.float32
    slope: np.float32
    condition_dim: int
    feature_dim: int  # frame features per net (0: none)
    joint_offset: np.ndarray  # (dof, 4, 4) float64, for frame features (else empty)
    joint_axis: np.ndarray  # (dof, 3) float64
    feature_scale: float


def _f32(t: torch.Tensor | np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(t.detach().to("cpu", torch.float32).numpy() if isinstance(t, torch.Tensor) else t)


def net_arrays(model) -> NetArrays:
    """The model's float32 weights (masked input layer included), copied once: valid while it is frozen."""
    layers = model._weights(torch.float32)
    (w_in, b_in), *hidden, (w_out, b_out) = layers
    config = model.config
    return NetArrays(
        _f32(w_in), _f32(_f32(b_in)[:, 0]), np.stack([_f32(w) for w, _ in hidden]), np.stack([_f32(b)[:, 0] for _, b in hidden]),
        _f32(w_out), _f32(_f32(b_out)[:, 0]), _f32(model.centre), _f32(model.half_range),
        model.lower.detach().cpu().double().numpy(), model.upper.detach().cpu().double().numpy(),
        config.components, np.float32(config.mean_range), np.float32(config.min_std), np.float32(config.leaky_slope),
        config.condition_dim, config.feature_dim,
        model.joint_offset.detach().cpu().double().numpy() if config.frame_features else np.zeros((0, 4, 4)),
        model.joint_axis.detach().cpu().double().numpy() if config.frame_features else np.zeros((0, 3)),
        model.feature_scale if config.frame_features else 1.0)


def sample_rows(net: NetArrays, x: np.ndarray, uniforms: np.ndarray, targets: np.ndarray | None = None,
                temperature: float = 1.0) -> np.ndarray:
    """(R, dof) float32 samples; `x` (R, condition + dof - 1 + features) float32 holds the normalised
    conditions (its joint and feature columns are overwritten), `uniforms` (dof, R, 2) float64 the
    draws, per joint; `targets` (R, condition) the raw conditions, for a model with frame features;
    `temperature` as in `AutoregressiveGMM.sample`.

    Per joint, the compiled net and mixture pick each row's component; the inverse-CDF draw is
    SciPy's, vectorised over the rows (the kernel cannot call it and still be cached on disk)."""
    dof = net.w_in.shape[0]
    q = np.empty((x.shape[0], dof), dtype=np.float32)
    walk = FrameWalk(net, targets) if net.feature_dim else None
    for i in range(dof):
        if walk is not None:
            walk.write(x, net.condition_dim + dof - 1)
        out = _net(x, i, net.w_in, net.b_in, net.w_hidden, net.b_hidden, net.w_out, net.b_out, net.slope)
        q[:, i] = draw_joint(net, out, uniforms[i], i, temperature)
        if i < dof - 1:
            x[:, net.condition_dim + i] = (q[:, i] - net.centre[i]) / net.half[i]
            if walk is not None:
                walk.advance(i, q[:, i])
    return q


class FrameWalk:
    """Each row's joint frame, walked one drawn joint at a time, and the target in it: the frame
    features of a pass, compiled. The bfloat16 pass, whose matmuls are torch's, walks its frames here
    too: in torch they are some fifteen small operations a joint (64 rows of a UR5's pass: 3.6 ms
    against 2.4 ms in float32 whole)."""

    def __init__(self, net: NetArrays, targets: np.ndarray):
        self.net = net
        self.frames = np.repeat(net.joint_offset[:1], targets.shape[0], axis=0)
        self.targets = targets.astype(np.float64)

    def write(self, x: np.ndarray, column: int) -> None:
        """The target in each row's current frame into x[:, column:] (float32)."""
        _write_features(x, self.frames, self.targets, column, self.net.feature_scale, self.net.feature_dim > 3)

    def advance(self, i: int, angles: np.ndarray) -> None:
        """From joint i's frames to joint i+1's, by the rows' drawn angles of joint i."""
        _advance_frames(self.frames, self.net.joint_axis[i], angles.astype(np.float64), self.net.joint_offset[i + 1])


@numba.njit(cache=True, nogil=True)
def _write_features(x, frames, targets, column, scale, pose):
    """Each row's target in its frame (`AutoregressiveGMM._features`) into x's feature columns."""
    for r in range(x.shape[0]):
        for a in range(3):
            d = 0.0
            for b in range(3):
                d += frames[r, b, a] * (targets[r, b] - frames[r, b, 3])
            x[r, column + a] = d / scale
        if pose:
            for col in range(2):
                for a in range(3):
                    d = 0.0
                    for b in range(3):
                        d += frames[r, b, a] * targets[r, 3 + 3 * col + b]
                    x[r, column + 3 + 3 * col + a] = d


@numba.njit(cache=True, nogil=True)
def _advance_frames(frames, axis, angles, offset):
    """frames (R, 4, 4) <- frames . rotation(axis, angle) . offset, row by row (Rodrigues)."""
    kx, ky, kz = axis[0], axis[1], axis[2]
    turn = np.eye(4)
    turned = np.empty((4, 4))
    for r in range(frames.shape[0]):
        s, c = np.sin(angles[r]), np.cos(angles[r])
        v = 1.0 - c
        turn[0, 0], turn[0, 1], turn[0, 2] = c + kx * kx * v, kx * ky * v - kz * s, kx * kz * v + ky * s
        turn[1, 0], turn[1, 1], turn[1, 2] = ky * kx * v + kz * s, c + ky * ky * v, ky * kz * v - kx * s
        turn[2, 0], turn[2, 1], turn[2, 2] = kz * kx * v - ky * s, kz * ky * v + kx * s, c + kz * kz * v
        frame = frames[r]
        _product4(frame, turn, turned)
        _product4(turned, offset, frame)


@numba.njit(cache=True, nogil=True)
def _product4(a, b, out):
    """out = a . b for 4 x 4 transforms, out not a or b (a BLAS call costs more than the sums)."""
    for i in range(4):
        for j in range(4):
            out[i, j] = a[i, 0] * b[0, j] + a[i, 1] * b[1, j] + a[i, 2] * b[2, j] + a[i, 3] * b[3, j]


def draw_joint(net: NetArrays, out: np.ndarray, uniforms: np.ndarray, i: int, temperature: float = 1.0) -> np.ndarray:
    """Joint i's draws (R,) float32 from its net's raw outputs `out` (R, 3K) float32 and `uniforms`
    (R, 2) float64: the component by the first uniform, the truncated normal's inverse CDF by the second
    (at `temperature`: the logits divided by it, the stds multiplied).
    A torch pass whose matmuls run in bfloat16 draws here too: the mixture's some twenty small torch
    operations per joint cost a third of a pass of 64 rows."""
    if temperature != 1.0:
        out = out.copy()
        out[:, : net.components] /= np.float32(temperature)
    mean, std = _choose(out, uniforms[:, 0], i, net.centre, net.half, net.components, net.mean_range, net.min_std)
    if temperature != 1.0:
        std = std * temperature
    lo, hi = net.lower[i], net.upper[i]
    cdf_lo, cdf_hi = ndtr((lo - mean) / std), ndtr((hi - mean) / std)
    value = mean + std * ndtri(cdf_lo + uniforms[:, 1] * (cdf_hi - cdf_lo))
    value = np.where(np.isfinite(value), value, mean)  # far in a tail the CDF underflows: the mass sits at the mean's side
    return np.clip(value, lo, hi).astype(np.float32)


@numba.njit(cache=True, nogil=True)
def _leaky(h: np.ndarray, slope: np.float32) -> None:
    rows, width = h.shape
    for r in range(rows):
        for j in range(width):
            if h[r, j] < 0:
                h[r, j] *= slope


@numba.njit(cache=True, nogil=True)
def _net(x, i, w_in, b_in, w_hidden, b_hidden, w_out, b_out, slope):
    """Joint i's net on every row: raw mixture outputs (R, 3K) float32."""
    h = np.dot(x, w_in[i]) + b_in[i]
    _leaky(h, slope)
    for layer in range(w_hidden.shape[0]):
        h = np.dot(h, w_hidden[layer, i]) + b_hidden[layer, i]
        _leaky(h, slope)
    return np.dot(h, w_out[i]) + b_out[i]


@numba.njit(cache=True, nogil=True)
def _choose(out, u, i, centre, half, k, mean_range, min_std):
    """Each row's mixture component of joint i, chosen by `u`, as (mean, std) float64."""
    rows = out.shape[0]
    spread = half[i] * mean_range
    two = np.float32(2.0)
    mean = np.empty(rows)
    std = np.empty(rows)
    for r in range(rows):
        # log-softmax weights, cumulated: the component is how many cumulated weights u exceeds.
        top = out[r, 0]
        for m in range(1, k):
            top = max(top, out[r, m])
        total = np.float32(0.0)
        for m in range(k):
            total += np.exp(out[r, m] - top)
        log_total = np.log(total)
        component, cumulated = 0, np.float32(0.0)
        for m in range(k - 1):
            cumulated += np.exp((out[r, m] - top) - log_total)
            if u[r] > np.float64(cumulated):
                component += 1
        mean[r] = centre[i] + spread * np.tanh(out[r, k + component])
        raw = out[r, 2 * k + component] - two
        std[r] = min_std + half[i] * (raw if raw > np.float32(20.0) else np.log1p(np.exp(raw)))
    return mean, std


def _compile() -> None:
    """Compile (or load from the on-disk cache) the joint pass at import, not inside a request's budget."""
    f32 = np.float32
    net = NetArrays(np.zeros((2, 3, 4), f32), np.zeros((2, 4), f32), np.zeros((1, 2, 4, 4), f32), np.zeros((1, 2, 4), f32),
                    np.zeros((2, 4, 6), f32), np.zeros((2, 6), f32), np.zeros(2, f32), np.ones(2, f32), -np.ones(2), np.ones(2),
                    2, f32(0.9), f32(0.01), f32(0.01), 2, 0, np.zeros((0, 4, 4)), np.zeros((0, 3)), 1.0)
    sample_rows(net, np.zeros((1, 3), f32), np.full((2, 1, 2), 0.5))
    featured = replace(net, w_in=np.zeros((2, 6, 4), f32), condition_dim=2, feature_dim=3, joint_offset=np.stack([np.eye(4)] * 2),
                       joint_axis=np.array([[0.0, 0.0, 1.0]] * 2))
    sample_rows(featured, np.zeros((1, 6), f32), np.full((2, 1, 2), 0.5), np.zeros((1, 3), f32))


_compile()
