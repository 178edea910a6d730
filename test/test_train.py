import pytest
import torch

from mace_ros.cli import main as cli
from mace_ros.errors import InvalidInputError
from mace_ros.prior.checkpoint import load_prior, read_checkpoint
from mace_ros.prior.dataset import Dataset


def test_tiny_training_run_lowers_nll_checkpoints_and_resumes(tmp_path, robot):
    data, out = tmp_path / "d.npz", tmp_path / "p.pt"
    assert cli(["gen-data", "--n", "3000", "--seed", "1", "--workers", "1", "--out", str(data)]) == 0
    args = ["train-prior", "--data", str(data), "--out", str(out), "--batch-size", "128", "--lr", "3e-3", "--threads", "1"]
    assert cli([*args, "--epochs", "1"]) == 0
    first = read_checkpoint(out)["training"]
    assert first["epochs_done"] == 1 and first["data"]["n"] == 3000
    assert cli([*args, "--epochs", "3", "--resume"]) == 0
    last = read_checkpoint(str(out).replace(".pt", ".last.pt"))["training"]
    assert [h["epoch"] for h in last["history"]] == [1, 2, 3]
    assert last["history"][0] == first["history"][0], "resume must continue the first run, not restart it"
    val = [h["val_nll"] for h in last["history"]]
    assert val[-1] <= val[0] + 0.05
    prior = load_prior(out, robot.spec)
    d = Dataset.load(data)
    q, tip = torch.from_numpy(d.q[:256]), torch.from_numpy(d.tip[:256])
    untrained = type(prior)(robot.lower, robot.upper, prior.position_mean, prior.position_std)
    assert prior.log_prob(q, tip).mean() > untrained.log_prob(q, tip).mean() + 1.0


def test_tiny_pose_prior_trains_and_its_samples_come_closer_to_the_pose(tmp_path, robot):
    """`train-prior --condition pose` on a small gen-data file: samples for held-out poses land nearer
    in position and orientation than an untrained pose prior's; the position prior is untouched."""
    from mace_ros.prior.dataset import generate
    from mace_ros.world.rotation import rotation_error

    data, out = tmp_path / "d.npz", tmp_path / "pose.pt"
    assert cli(["gen-data", "--n", "20000", "--seed", "1", "--workers", "1", "--out", str(data)]) == 0
    assert cli(["train-prior", "--data", str(data), "--out", str(out), "--batch-size", "256", "--lr", "3e-3",
                "--threads", "1", "--epochs", "12", "--condition", "pose"]) == 0
    prior = load_prior(out, robot.spec)
    assert prior.config.condition == "pose" and read_checkpoint(out)["architecture"]["condition"] == "pose"
    held_out = generate(200, seed=5, workers=1, progress=False)
    position, rotation = torch.from_numpy(held_out.tip), torch.from_numpy(held_out.rotation)
    untrained = type(prior)(robot.lower, robot.upper, prior.position_mean, prior.position_std, prior.config)
    errors = []
    for model in (untrained, prior):
        q = model.sample(model.condition(position, rotation), 8, generator=torch.Generator().manual_seed(0)).reshape(-1, 7)
        pose = robot.tip_pose(q)
        errors.append(((pose[:, :3, 3] - position.repeat_interleave(8, 0)).norm(dim=1).median().item(),
                       rotation_error(rotation.repeat_interleave(8, 0), pose[:, :3, :3]).norm(dim=1).median().item()))
    (p0, r0), (p1, r1) = errors
    assert p1 < 0.5 * p0 and r1 < 0.85 * r0, errors
    # A pose prior refuses a position-only condition; the shipped position prior loads as before.
    with pytest.raises(InvalidInputError):
        prior.condition(position)
    assert load_prior(robot=robot.spec).config.condition == "position"


def test_init_from_continues_a_checkpoint_under_a_fresh_schedule_and_refuses_a_mismatch(tmp_path, robot):
    """`--init-from`: the run starts from the checkpoint's weights (its first validation NLL is near the
    source's, far below a fresh start's), records where it came from, and refuses another condition."""
    data, source, tuned, fresh = (tmp_path / n for n in ("d.npz", "source.pt", "tuned.pt", "fresh.pt"))
    assert cli(["gen-data", "--n", "4000", "--seed", "2", "--workers", "1", "--out", str(data)]) == 0
    common = ["train-prior", "--data", str(data), "--batch-size", "128", "--threads", "1"]
    assert cli([*common, "--out", str(source), "--lr", "3e-3", "--epochs", "3"]) == 0
    assert cli([*common, "--out", str(fresh), "--lr", "1e-4", "--epochs", "1"]) == 0
    assert cli([*common, "--out", str(tuned), "--lr", "1e-4", "--epochs", "1", "--init-from", str(source)]) == 0
    source_nll = read_checkpoint(source)["training"]["best_val_nll"]  # the best epoch's, which is what source.pt holds
    tuned_training, fresh_nll = read_checkpoint(tuned)["training"], read_checkpoint(fresh)["training"]["best_val_nll"]
    assert tuned_training["best_val_nll"] < source_nll + 0.1 < fresh_nll, (source_nll, tuned_training["best_val_nll"], fresh_nll)
    source_training = read_checkpoint(source)["training"]
    assert tuned_training["init_from"]["epochs_done"] == source_training["epochs_done"] and tuned_training["init_from"]["data_n"] == 4000
    with pytest.raises(InvalidInputError, match="architecture"):
        cli([*common, "--out", str(tmp_path / "pose.pt"), "--epochs", "1", "--condition", "pose", "--init-from", str(source)])
    with pytest.raises(InvalidInputError, match="architecture"):
        cli([*common, "--out", str(tmp_path / "k3.pt"), "--epochs", "1", "--components", "3", "--init-from", str(source)])
    with pytest.raises(InvalidInputError, match="components"):
        cli([*common, "--out", str(tmp_path / "k0.pt"), "--epochs", "1", "--components", "0"])


def test_frame_feature_prior_trains_and_carries_its_chain(tmp_path, robot):
    """`train-prior --frame-features`: the checkpoint records the architecture and the arm's joint
    frames, loads without the robot's help and learns (its NLL below an untrained twin's)."""
    data, out = tmp_path / "d.npz", tmp_path / "ff.pt"
    assert cli(["gen-data", "--n", "3000", "--seed", "1", "--workers", "1", "--out", str(data)]) == 0
    assert cli(["train-prior", "--data", str(data), "--out", str(out), "--batch-size", "128", "--lr", "3e-3", "--threads", "1",
                "--epochs", "2", "--frame-features"]) == 0
    prior = load_prior(out)
    assert prior.config.frame_features and read_checkpoint(out)["architecture"]["frame_features"]
    offsets, axes = robot.joint_offsets()
    torch.testing.assert_close(prior.joint_offset, offsets)
    torch.testing.assert_close(prior.joint_axis, axes)
    d = Dataset.load(data)
    q, tip = torch.from_numpy(d.q[:256]), torch.from_numpy(d.tip[:256])
    untrained = type(prior)(robot.lower, robot.upper, prior.position_mean, prior.position_std, prior.config, chain=(offsets, axes))
    assert prior.log_prob(q, tip).mean() > untrained.log_prob(q, tip).mean() + 1.0
