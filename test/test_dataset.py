import numpy as np
import torch

from mace_ros.prior.dataset import Dataset, generate


def test_dataset_is_deterministic_valid_and_round_trips(tmp_path, robot, world):
    a = generate(600, seed=3, workers=1, progress=False)
    b = generate(600, seed=3, workers=2, progress=False)
    np.testing.assert_array_equal(a.q, b.q)
    assert a.q.shape == (600, 7) and a.tip.shape == (600, 3)
    q = torch.from_numpy(a.q)
    assert robot.within_limits(q).all()
    assert not world.collides(q, include_world=False).any()
    np.testing.assert_allclose(robot.tip_position(q).numpy(), a.tip, atol=1e-5)
    # Tip rotations too, so one file trains the position and the pose prior.
    np.testing.assert_allclose(robot.link_poses(q)["panda_hand"][:, :3, :3].numpy(), a.rotation, atol=1e-5)
    assert a.meta["seed"] == 3 and a.meta["tip_link"] == "panda_hand"
    path = tmp_path / "d.npz"
    a.save(path)
    c = Dataset.load(path)
    np.testing.assert_array_equal(c.q, a.q)
    np.testing.assert_array_equal(c.rotation, a.rotation)
    assert c.meta == a.meta
    assert not np.array_equal(generate(600, seed=4, workers=1, progress=False).q, a.q)
