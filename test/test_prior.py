import math

import pytest
import torch

from mace_ros.errors import CheckpointMismatchError, InvalidInputError
from mace_ros.prior.checkpoint import load_prior, save_prior
from mace_ros.prior.model import AutoregressiveGMM, PriorConfig
from mace_ros.world.robot import RobotSpec


@pytest.fixture()
def model(robot):
    torch.manual_seed(0)
    return AutoregressiveGMM(robot.lower, robot.upper, torch.tensor([0.0, 0.0, 0.5]), torch.tensor([0.4, 0.4, 0.3]))


def test_architecture_is_the_papers(model):
    assert model.config.layers == 5 and model.config.hidden == 200 and model.config.components == 2
    n_params = sum(p.numel() for p in model.parameters())
    assert 1.0e6 < n_params < 1.2e6


def test_samples_are_inside_the_limits_and_batched_over_targets(model, robot):
    targets = torch.tensor([[0.5, 0.0, 0.5], [0.3, 0.3, 0.2], [5.0, 5.0, 5.0]])
    q = model.sample(targets, 500, generator=torch.Generator().manual_seed(0))
    assert q.shape == (3, 500, 7)
    assert robot.within_limits(q.reshape(-1, 7)).all()
    assert model.sample(targets[0], 4).shape == (4, 7)


def test_sampling_is_deterministic_under_a_seed(model):
    t = torch.tensor([0.4, 0.1, 0.4])
    a = model.sample(t, 16, generator=torch.Generator().manual_seed(5))
    b = model.sample(t, 16, generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(a, b)


def test_log_prob_batches_like_one_target_at_a_time(model):
    targets = torch.tensor([[0.5, 0.0, 0.5], [0.3, 0.3, 0.2]])
    q = model.sample(targets, 8).reshape(-1, 7)
    batched = model.log_prob(q, targets.repeat_interleave(8, 0))
    one = torch.cat([model.log_prob(q[i * 8 : (i + 1) * 8], targets[i]) for i in range(2)])
    torch.testing.assert_close(batched, one, rtol=1e-4, atol=1e-4)


def test_each_conditional_is_a_normalised_truncated_density(model, robot):
    """Integrate p(q_j | target, q_<j) over joint j's range: the truncation must make it 1."""
    target = torch.tensor([0.4, -0.2, 0.6])
    base = model.sample(target, 1)[0]
    for j in (0, 3, 6):
        grid = torch.linspace(float(robot.lower[j]), float(robot.upper[j]), 20001)
        q = base.repeat(len(grid), 1)
        q[:, j] = grid
        # Only joint j's factor varies along the grid (later joints' factors change too, so isolate j).
        x = model._normalise(target.expand(len(grid), 3), q).unsqueeze(0)
        out = model._hidden(x, slice(j, j + 1))
        density = model._joint_log_prob(out, grid.unsqueeze(0), slice(j, j + 1)).exp()[0]
        integral = torch.trapezoid(density, grid).item()
        assert integral == pytest.approx(1.0, abs=0.02)


def test_log_prob_is_differentiable(model):
    t = torch.tensor([0.5, 0.0, 0.5])
    q = model.sample(t, 32)
    loss = -model.log_prob(q, t).mean()
    loss.backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())
    assert math.isfinite(loss.item())


@pytest.mark.parametrize("bad", [torch.zeros(2), torch.tensor([float("nan"), 0.0, 0.0]), torch.zeros(2, 4)])
def test_bad_targets_raise(model, bad):
    with pytest.raises(InvalidInputError):
        model.sample(bad, 4)


def test_copy_is_independent(model):
    clone = model.copy()
    with torch.no_grad():
        clone.w_out.add_(1.0)
    assert not torch.equal(clone.w_out, model.w_out)


def test_checkpoint_round_trip_and_robot_mismatch(tmp_path, model, robot):
    path = tmp_path / "p.pt"
    save_prior(path, model, robot.spec, training={"data": {"n": 10}}, metrics={"val_nll": 1.0})
    loaded = load_prior(path, robot.spec)
    t = torch.tensor([0.5, 0.0, 0.5])
    q = model.sample(t, 4)
    torch.testing.assert_close(loaded.log_prob(q, t), model.log_prob(q, t))
    assert loaded.metadata["robot"]["tip_link"] == "panda_hand"
    assert loaded.metadata["metrics"]["val_nll"] == 1.0
    with pytest.raises(CheckpointMismatchError, match="tip_link"):
        load_prior(path, RobotSpec.from_yaml(tip_link="panda_link7"))
    narrower = RobotSpec.from_yaml(upper=[2.0, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
    with pytest.raises(CheckpointMismatchError, match="upper limits"):
        load_prior(path, narrower)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(Exception):
        load_prior(tmp_path / "junk.pt")


@pytest.fixture()
def pose_model(robot):
    from mace_ros.prior.model import PriorConfig

    torch.manual_seed(0)
    return AutoregressiveGMM(robot.lower, robot.upper, torch.tensor([0.0, 0.0, 0.5]), torch.tensor([0.4, 0.4, 0.3]),
                             PriorConfig(condition="pose"))


def test_pose_prior_conditions_on_position_and_six_d_rotation(pose_model, robot):
    q0 = torch.tensor([[0.3, 0.2, -0.2, -2.0, 0.1, 2.2, 0.5], [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]])
    pose = robot.tip_pose(q0)
    condition = pose_model.condition(pose[:, :3, 3], pose[:, :3, :3])
    assert condition.shape == (2, 9)
    torch.testing.assert_close(condition[:, 3:6], pose[:, :3, 0])
    q = pose_model.sample(condition, 50, generator=torch.Generator().manual_seed(0))
    assert q.shape == (2, 50, 7) and robot.within_limits(q.reshape(-1, 7)).all()
    batched = pose_model.log_prob(q.reshape(-1, 7), condition.repeat_interleave(50, 0))
    one = torch.cat([pose_model.log_prob(q[i], condition[i]) for i in range(2)])
    torch.testing.assert_close(batched, one, rtol=1e-4, atol=1e-4)
    # The rotation matters: the same position with another orientation is another distribution.
    other = pose_model.condition(pose[:1, :3, 3], pose[1:, :3, :3])
    assert not torch.allclose(pose_model.log_prob(q[0], other), pose_model.log_prob(q[0], condition[0]))
    for bad in (pose[:, :3, 3], torch.zeros(2, 4), torch.full((9,), float("nan"))):
        with pytest.raises(InvalidInputError):
            pose_model.sample(bad, 4)
    with pytest.raises(InvalidInputError):
        pose_model.condition(pose[:, :3, 3])  # a pose prior needs the orientation
    with pytest.raises(InvalidInputError):
        pose_model.condition(pose[:, :3, 3], pose[:1, :3, :3])


def test_pose_prior_is_autoregressive(pose_model):
    """Joint i's mixture depends on the condition and joints before i only."""
    condition = torch.randn(1, 9).expand(2, 9)
    q = torch.zeros(2, 7)
    q[1, 4] = 1.0  # differs in joint 5 only
    x = pose_model._normalise(condition, q).unsqueeze(0).expand(7, -1, -1)
    out = pose_model._hidden(x, slice(None))
    torch.testing.assert_close(out[:5, 0], out[:5, 1])
    assert not torch.allclose(out[5:, 0], out[5:, 1])


def test_pose_checkpoint_round_trip(tmp_path, pose_model, robot):
    path = tmp_path / "pose.pt"
    save_prior(path, pose_model, robot.spec, training={})
    loaded = load_prior(path, robot.spec)
    assert loaded.config.condition == "pose"
    c = torch.randn(9)
    q = pose_model.sample(c, 4)
    torch.testing.assert_close(loaded.log_prob(q, c), pose_model.log_prob(q, c))
    copy = pose_model.copy()
    torch.testing.assert_close(copy.log_prob(q, c), pose_model.log_prob(q, c))


def test_a_frozen_model_samples_its_current_weights_after_training(prior):
    """The cast weights a frozen model keeps must not outlive a change: train a copy, freeze it, and
    its samples follow the new weights (what a tuned posterior served after its tune relies on)."""
    import copy

    condition = prior.condition(torch.tensor([0.5, 0.0, 0.4]))[0]
    model = copy.deepcopy(prior).set_precision("bfloat16")
    before = model.sample(condition, 64, generator=torch.Generator().manual_seed(0))
    model.requires_grad_(True)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2, fused=True)
    loss = -model.log_prob(before, condition).mean()
    loss.backward()
    optimizer.step()
    model.requires_grad_(False)
    after = model.sample(condition, 64, generator=torch.Generator().manual_seed(0))
    fresh = copy.deepcopy(model).sample(condition, 64, generator=torch.Generator().manual_seed(0))
    assert not torch.equal(before, after)
    assert torch.equal(after, fresh)
    assert not any(p.requires_grad for p in prior.parameters()), "a loaded prior is served frozen"


@pytest.mark.parametrize("first", [0, 3, 6, 7])
def test_complete_keeps_the_prefix_and_draws_the_rest_as_sample_does(robot, first):
    """`complete(q, first, ...)`: joints before `first` stay as given, the rest are drawn as `sample`
    draws them (from one seed, the same numbers where the whole configuration is drawn); nothing is
    drawn past the last joint."""
    prior = load_prior(robot=robot.spec).set_precision("float32").set_compiled(False)
    g = torch.Generator().manual_seed(3)
    q = robot.uniform(32, generator=g)
    target = robot.tip_position(q)
    done = prior.complete(q, first, target, generator=torch.Generator().manual_seed(4))
    assert done.shape == q.shape and torch.equal(done[:, :first], q[:, :first])
    assert bool(robot.within_limits(done).all())
    if first == robot.dof:
        assert torch.equal(done, q)
    else:
        assert not torch.equal(done[:, first:], q[:, first:])
    if first == 0:  # one row, one seed: the same uniforms in the same order
        one = prior.complete(q[:1], 0, target[:1], generator=torch.Generator().manual_seed(4))
        torch.testing.assert_close(one, prior.sample(target[0], 1, generator=torch.Generator().manual_seed(4)), atol=1e-5, rtol=0)


@pytest.mark.parametrize("condition", ["position", "pose"])
def test_frame_features_walk_the_robots_joint_frames(robot, condition):
    """A frame-feature prior places joint i's frame from the joints before it: its origin and axis are
    the robot's own forward kinematics' (random, zero and limit configurations), and the features are
    the target in that frame (zero where the target is the frame's origin)."""
    model = AutoregressiveGMM(robot.lower, robot.upper, torch.tensor([0.0, 0.0, 0.5]), torch.tensor([0.4, 0.4, 0.3]),
                              PriorConfig(condition=condition, frame_features=True), chain=robot.joint_offsets())
    g = torch.Generator().manual_seed(2)
    q = torch.cat([robot.uniform(64, generator=g), torch.zeros(1, robot.dof), robot.lower[None], robot.upper[None]])
    fk = robot.kinematics(q)
    frame = model._first_frame(len(q))
    for i in range(robot.dof):
        torch.testing.assert_close(frame[:, :3, 3], fk.joint_origins[:, i], atol=1e-5, rtol=0)
        torch.testing.assert_close(frame[:, :3, :3] @ model.joint_axis[i], fk.joint_axes[:, i], atol=1e-5, rtol=0)
        torch.testing.assert_close(torch.linalg.det(frame[:, :3, :3]), torch.ones(len(q)), atol=1e-5, rtol=0)
        at_origin = model.condition(frame[:, :3, 3], frame[:, :3, :3])
        features = model._features(frame, at_origin)
        torch.testing.assert_close(features[:, :3], torch.zeros(len(q), 3), atol=1e-5, rtol=0)
        if condition == "pose":  # the frame's own rotation, seen from itself: the identity's first two columns
            torch.testing.assert_close(features[:, 3:], torch.tensor([1.0, 0, 0, 0, 1, 0]).expand(len(q), 6), atol=1e-5, rtol=0)
        if i < robot.dof - 1:
            frame = model._next_frame(frame, i, q[:, i])
    with pytest.raises(InvalidInputError, match="joint offsets"):
        AutoregressiveGMM(robot.lower, robot.upper, torch.zeros(3), torch.ones(3), PriorConfig(frame_features=True),
                          chain=(torch.eye(4).repeat(3, 1, 1), torch.zeros(3, 3)))
