import threading
import time

import pytest
import torch
from torch import nn

from mace_ros.errors import InvalidInputError
from mace_ros.mace import MaceTuner, Scores, TunerConfig


class Gaussian(nn.Module):
    """A 2-D diagonal Gaussian: the smallest model with sample and log_prob."""

    def __init__(self):
        super().__init__()
        self.mean = nn.Parameter(torch.zeros(2))
        self.log_std = nn.Parameter(torch.zeros(2))

    def sample(self, n, generator=None):
        with torch.no_grad():
            return self.mean + self.log_std.exp() * torch.randn(n, 2, generator=generator)

    def log_prob(self, x):
        return torch.distributions.Normal(self.mean, self.log_std.exp()).log_prob(x).sum(-1)


def toy_score(x):
    """Score peaks at (2, -1); points with x0 < 0 are 'in collision'."""
    distance = (x - torch.tensor([2.0, -1.0])).norm(dim=1)
    valid = x[:, 0] > 0
    return Scores(torch.where(valid, torch.exp(-distance), torch.zeros_like(distance)), valid, distance)


def mean_score(model, n=4000):
    return toy_score(model.sample(n, torch.Generator().manual_seed(1))).score.mean().item()


@pytest.mark.parametrize("objective, gain", [("mace", 0.8), ("is", 0.1)])  # IS is the paper's weaker baseline
def test_tuning_raises_the_score_and_leaves_the_prior_untouched(objective, gain):
    prior = Gaussian()
    before = {k: v.clone() for k, v in prior.state_dict().items()}
    config = TunerConfig(n_samples=128, quantile=1 / 8, lr=0.05, max_iterations=150, time_budget_s=30, objective=objective)
    result = MaceTuner(config).tune(prior, toy_score)
    assert mean_score(result.model) > mean_score(prior) + gain
    for k, v in prior.state_dict().items():
        torch.testing.assert_close(v, before[k])
    assert result.iterations == 150 and not result.cancelled


def test_mace_reaches_a_target_success_rate_and_reports_progress():
    seen = []
    config = TunerConfig(n_samples=128, quantile=1 / 8, lr=0.05, time_budget_s=30, target_success_rate=0.99)
    result = MaceTuner(config).tune(Gaussian(), toy_score, on_progress=seen.append)
    assert result.reached_target and result.success_rate >= 0.99
    assert [p.iteration for p in seen] == list(range(1, result.iterations + 1))
    assert all(0 <= p.elite_threshold <= 1 and p.best_error >= 0 for p in seen)


def test_deterministic_under_a_seed():
    config = TunerConfig(n_samples=64, lr=0.05, max_iterations=20, time_budget_s=30, seed=3)
    a = MaceTuner(config).tune(Gaussian(), toy_score)
    b = MaceTuner(config).tune(Gaussian(), toy_score)
    torch.testing.assert_close(a.model.mean, b.model.mean)


def test_respects_the_time_budget():
    def slow_score(x):
        time.sleep(0.05)
        return toy_score(x)

    seen = []
    result = MaceTuner(TunerConfig(n_samples=64, time_budget_s=0.3)).tune(Gaussian(), slow_score, on_progress=seen.append)
    # Each iteration sleeps 50 ms, so at most 7 fit in 0.3 s on any machine; it ran until the budget
    # was spent (not cancelled, no other limit), and no iteration started once it was: the one before
    # the last ended inside the budget, by the tuner's own clock. (How long it overran is a bench's.)
    assert 1 <= result.iterations <= 7 and len(seen) == result.iterations and not result.cancelled
    assert result.elapsed_s >= 0.3
    assert len(seen) < 2 or seen[-2].elapsed_s < 0.3, [p.elapsed_s for p in seen]


def test_cancellation_from_another_thread():
    """Cancelled from another thread while it runs, a 60 s tune stops after the iteration it is in."""
    tuner = MaceTuner(TunerConfig(n_samples=64, time_budget_s=60))
    running, cancelled = threading.Event(), threading.Event()

    def canceller():
        assert running.wait(60)
        tuner.cancel()
        cancelled.set()

    def on_progress(p):
        if p.iteration == 3:  # the tune runs: cancel it from the other thread, and wait until that is done
            running.set()
            assert cancelled.wait(60)

    thread = threading.Thread(target=canceller)
    thread.start()
    result = tuner.tune(Gaussian(), toy_score, on_progress=on_progress)
    thread.join(60)
    assert cancelled.is_set() and result.cancelled and result.iterations == 3


@pytest.mark.parametrize(
    "config",
    [TunerConfig(n_samples=0), TunerConfig(n_samples=8, quantile=0.01), TunerConfig(lr=-1), TunerConfig(time_budget_s=0), TunerConfig(objective="sgd")],
)
def test_bad_settings_are_refused(config):
    with pytest.raises(InvalidInputError):
        MaceTuner(config)


class BoundedToy:
    """toy_score with its cheap upper bound: the tuner then scores only what can enter the elite."""

    def __init__(self):
        self.scored = 0

    def upper_bound(self, x):
        return torch.exp(-(x - torch.tensor([2.0, -1.0])).norm(dim=1))

    def __call__(self, x):
        self.scored += len(x)
        return toy_score(x)


def test_bounded_scoring_picks_the_same_elite_with_fewer_evaluations():
    x = torch.randn(512, 2, generator=torch.Generator().manual_seed(0)) + torch.tensor([1.0, 0.0])
    full = toy_score(x)
    expected = set(torch.argsort(full.score, descending=True)[:32].tolist())
    score = BoundedToy()
    tuner = MaceTuner(TunerConfig(n_samples=512, quantile=1 / 16, success_sample=64))
    elite, delta, success, _, _ = tuner._bounded_elite(x, score, 32, torch.Generator().manual_seed(1))
    assert set(elite.tolist()) == expected
    assert delta == pytest.approx(full.score[elite].min().item())
    assert score.scored < 512 and 0 < success <= 1


def test_bounded_tuning_improves_the_toy_model():
    result = MaceTuner(TunerConfig(n_samples=128, quantile=1 / 8, lr=0.05, max_iterations=150, time_budget_s=30)).tune(Gaussian(), BoundedToy())
    assert mean_score(result.model) > mean_score(Gaussian()) + 0.8
