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
from dataclasses import dataclass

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
        config.condition_dim)


def sample_rows(net: NetArrays, x: np.ndarray, uniforms: np.ndarray) -> np.ndarray:
    """(R, dof) float32 samples; `x` (R, condition + dof - 1) float32 holds the normalised conditions
    (its joint columns are overwritten), `uniforms` (dof, R, 2) float64 the draws, per joint.

    Per joint, the compiled net and mixture pick each row's component; the inverse-CDF draw is
    SciPy's, vectorised over the rows (the kernel cannot call it and still be cached on disk)."""
    dof = net.w_in.shape[0]
    q = np.empty((x.shape[0], dof), dtype=np.float32)
    for i in range(dof):
        out = _net(x, i, net.w_in, net.b_in, net.w_hidden, net.b_hidden, net.w_out, net.b_out, net.slope)
        q[:, i] = draw_joint(net, out, uniforms[i], i)
        if i < dof - 1:
            x[:, net.condition_dim + i] = (q[:, i] - net.centre[i]) / net.half[i]
    return q


def draw_joint(net: NetArrays, out: np.ndarray, uniforms: np.ndarray, i: int) -> np.ndarray:
    """Joint i's draws (R,) float32 from its net's raw outputs `out` (R, 3K) float32 and `uniforms`
    (R, 2) float64: the component by the first uniform, the truncated normal's inverse CDF by the second.
    A torch pass whose matmuls run in bfloat16 draws here too: the mixture's some twenty small torch
    operations per joint cost a third of a pass of 64 rows."""
    mean, std = _choose(out, uniforms[:, 0], i, net.centre, net.half, net.components, net.mean_range, net.min_std)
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
                    2, f32(0.9), f32(0.01), f32(0.01), 2)
    sample_rows(net, np.zeros((1, 3), f32), np.full((2, 1, 2), 0.5))


_compile()
