import torch

from mace_ros.cli import main as cli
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
