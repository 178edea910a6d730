"""The compiled sampling pass against the prior's torch path: each joint's net and mixture choice to float32 rounding (2e-5)
on random inputs, and whole samples from the same seed, for the position and the pose prior, a
three-component mixture and nets with frame features (whose frames the kernel walks as the torch path does),
untempered and tempered."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from mace_ros.errors import InvalidInputError
from mace_ros.paths import DEFAULT_POSE_PRIOR, DEFAULT_PRIOR
from mace_ros.prior import kernel
from mace_ros.prior.checkpoint import load_prior
from mace_ros.prior.model import AutoregressiveGMM


FRESH = {"three components": ("position", {"components": 3}), "frame features": ("position", {"frame_features": True}),
         "pose frame features": ("pose", {"frame_features": True})}


@pytest.fixture(scope="module", params=["position", "pose", *FRESH])
def prior(request, robot):
    if request.param in FRESH:  # `train-prior --components 3` / `--frame-features`'s architectures, their initial weights
        condition, change = FRESH[request.param]
        shipped = load_prior(DEFAULT_PRIOR if condition == "position" else DEFAULT_POSE_PRIOR, robot.spec)
        torch.manual_seed(0)
        fresh = AutoregressiveGMM(shipped.lower, shipped.upper, shipped.position_mean, shipped.position_std,
                                  replace(shipped.config, **change), chain=robot.joint_offsets())
        return fresh.eval().requires_grad_(False).set_precision("float32")
    path = DEFAULT_PRIOR if request.param == "position" else DEFAULT_POSE_PRIOR
    return load_prior(path, robot.spec).set_precision("float32")


def _conditions(prior, robot, n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    tips = robot.tip_pose(robot.uniform(n, generator=g))
    return prior.condition(tips[:, :3, 3], tips[:, :3, :3])


def test_each_joint_net_and_component_match_torch(prior):
    rows, d = 96, prior.dof
    g = torch.Generator().manual_seed(0)
    x = torch.cat([torch.randn(rows, prior.condition_dim, generator=g), torch.rand(rows, d - 1, generator=g) * 2 - 1,
                   torch.randn(rows, prior.config.feature_dim, generator=g)], dim=1)
    u = torch.rand(rows, generator=g, dtype=torch.float64)
    u[:8] = torch.tensor([0.0, 1.0, 0.5, 1e-12, 1 - 1e-12, 0.25, 0.75, 0.999])  # degenerate draws
    net = kernel.net_arrays(prior)
    with torch.no_grad():
        for i in range(d):
            h = x
            layers = prior._weights(torch.float32)
            for k, (w, b) in enumerate(layers):
                h = torch.addmm(b[i, 0], h, w[i])
                if k < len(layers) - 1:
                    h = torch.nn.functional.leaky_relu(h, prior.config.leaky_slope)
            log_w, mean, std = (v[0] for v in prior._mixture(h.unsqueeze(0), slice(i, i + 1)))
            component = (u[:, None] > log_w.exp().cumsum(-1)[:, :-1].double()).sum(-1, keepdim=True)
            want_mean, want_std = mean.gather(-1, component)[:, 0].double(), std.gather(-1, component)[:, 0].double()
            out = kernel._net(x.numpy().copy(), i, net.w_in, net.b_in, net.w_hidden, net.b_hidden, net.w_out, net.b_out, net.slope)
            np.testing.assert_allclose(out, h.numpy(), atol=2e-5, rtol=1e-5)
            got_mean, got_std = kernel._choose(h.numpy(), u.numpy(), i, net.centre, net.half, net.components, net.mean_range,
                                               net.min_std)
            np.testing.assert_allclose(got_mean, want_mean.numpy(), atol=2e-5, rtol=1e-5)
            np.testing.assert_allclose(got_std, want_std.numpy(), atol=2e-5, rtol=1e-5)


def test_samples_from_one_seed_match_the_torch_path(prior, robot):
    conditions = _conditions(prior, robot, 3, seed=1)
    torch_path = prior.set_compiled(False).sample(conditions, 64, generator=torch.Generator().manual_seed(5))
    compiled = prior.set_compiled(True).sample(conditions, 64, generator=torch.Generator().manual_seed(5))
    assert compiled.shape == torch_path.shape == (3, 64, prior.dof) and compiled.dtype == torch.float32
    difference = (compiled - torch_path).abs()
    # Float32 nets summed by two BLAS libraries: equal to rounding, which the autoregression carries on.
    assert difference.median() < 1e-5 and difference.max() < 1e-2
    assert bool(((compiled >= prior.lower) & (compiled <= prior.upper)).all())
    single = prior.sample(conditions[0], 16, generator=torch.Generator().manual_seed(5))
    assert single.shape == (16, prior.dof)


def test_a_model_being_trained_samples_on_the_torch_path_and_never_from_stale_weights(prior, robot):
    tuned = prior.copy()  # a posterior before tuning: its parameters require grad
    assert tuned.compiled and not tuned._compiled_pass()
    tuned.requires_grad_(False)
    conditions = _conditions(prior, robot, 1, seed=2)
    before = tuned.sample(conditions, 32, generator=torch.Generator().manual_seed(9))  # compiled: its arrays are kept
    with torch.no_grad():
        tuned.b_out[..., prior.config.components : 2 * prior.config.components] += 0.5  # the means move, in place, as an optimiser step moves them
    compiled = tuned.sample(conditions, 32, generator=torch.Generator().manual_seed(9))
    reference = tuned.set_compiled(False).sample(conditions, 32, generator=torch.Generator().manual_seed(9))
    assert (compiled - reference).abs().median() < 1e-5
    assert (compiled - before).abs().max() > 1e-3  # the new weights, not the kept copy


def test_set_compiled_false_keeps_the_torch_path(prior):
    assert not prior.copy().set_compiled(False)._compiled_pass()


def test_bfloat16_passes_draw_the_mixture_compiled_as_the_torch_path_draws_it(prior, robot):
    """Matmuls in bfloat16 stay torch's; the mixture's draw is the kernel's, from the same uniforms."""
    conditions = _conditions(prior, robot, 2, seed=3)
    try:
        prior.set_precision("bfloat16")
        torch_path = prior.set_compiled(False).sample(conditions, 48, generator=torch.Generator().manual_seed(4))
        compiled = prior.set_compiled(True).sample(conditions, 48, generator=torch.Generator().manual_seed(4))
    finally:
        prior.set_precision("float32").set_compiled(True)
    difference = (compiled - torch_path).abs()
    assert compiled.shape == (2, 48, prior.dof) and difference.median() < 1e-5 and difference.max() < 1e-2
    assert bool(((compiled >= prior.lower) & (compiled <= prior.upper)).all())


def test_small_bfloat16_passes_run_the_float32_kernel_whole(prior, robot):
    """Below FLOAT32_PASS_BELOW rows a bfloat16 model's pass is the float32 kernel's, draw for draw
    (its torch matmuls cost more than the arithmetic there); from there on its matmuls are bfloat16."""
    from mace_ros.prior.model import FLOAT32_PASS_BELOW

    conditions = _conditions(prior, robot, 2, seed=5)
    small, large = (FLOAT32_PASS_BELOW - 1) // 2, FLOAT32_PASS_BELOW // 2
    try:
        float32 = [prior.sample(conditions, n, generator=torch.Generator().manual_seed(6)) for n in (small, large)]
        prior.set_precision("bfloat16")
        bfloat16 = [prior.sample(conditions, n, generator=torch.Generator().manual_seed(6)) for n in (small, large)]
    finally:
        prior.set_precision("float32")
    assert torch.equal(bfloat16[0], float32[0])
    assert not torch.equal(bfloat16[1], float32[1])
    assert (bfloat16[1] - float32[1]).abs().median() < 0.05  # the same draws but for bfloat16's rounding


@pytest.mark.parametrize("precision", ["float32", "bfloat16"])
def test_tempered_samples_match_the_torch_path(prior, robot, precision):
    """A temperature divides the mixture logits and multiplies the stds on both paths alike; at 1 the
    draws are the untempered ones."""
    conditions = _conditions(prior, robot, 2, seed=7)
    try:
        prior.set_precision(precision)
        torch_path = prior.set_compiled(False).sample(conditions, 48, generator=torch.Generator().manual_seed(8), temperature=2.0)
        compiled = prior.set_compiled(True).sample(conditions, 48, generator=torch.Generator().manual_seed(8), temperature=2.0)
        plain = prior.sample(conditions, 48, generator=torch.Generator().manual_seed(8))
        at_one = prior.sample(conditions, 48, generator=torch.Generator().manual_seed(8), temperature=1.0)
    finally:
        prior.set_precision("float32").set_compiled(True)
    difference = (compiled - torch_path).abs()
    assert difference.median() < 1e-5 and difference.max() < 1e-2
    assert torch.equal(plain, at_one) and not torch.equal(plain, compiled)
    assert bool(((compiled >= prior.lower) & (compiled <= prior.upper)).all())
    with pytest.raises(InvalidInputError):
        prior.sample(conditions, 4, temperature=0.0)


@pytest.mark.parametrize("path", [DEFAULT_PRIOR, DEFAULT_POSE_PRIOR])
def test_a_trained_prior_draws_farther_from_its_target_when_tempered(path, robot):
    prior = load_prior(path, robot.spec)
    misses = []
    for seed in range(3):
        target = robot.tip_pose(robot.uniform(1, generator=torch.Generator().manual_seed(seed)))[0]
        condition = prior.condition(target[:3, 3], target[:3, :3])[0]
        for temperature in (1.0, 2.0):
            q = prior.sample(condition, 400, generator=torch.Generator().manual_seed(seed), temperature=temperature)
            misses.append(float((robot.tip_position(q) - target[:3, 3]).norm(dim=1).median()))
    sharp, wide = misses[0::2], misses[1::2]
    assert all(w > 1.2 * s for s, w in zip(sharp, wide)), (sharp, wide)
