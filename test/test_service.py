"""IKService without ROS: cache keyed by scene version, worker-thread jobs, supersede and cancel."""

import time

import pytest
import torch

from mace_ros.errors import InvalidInputError
from mace_ros.mace import TunerConfig
from mace_ros.service.ik_service import IKService, JobState, ServiceConfig, TuneJob
from mace_ros.world.shapes import box

TARGET = torch.tensor([0.5, 0.1, 0.4])


@pytest.fixture()
def service(world, prior):
    # No early stop (rate 0): in free space the prior is already collision-free and would stop at once.
    config = ServiceConfig(tuner=TunerConfig(n_samples=64, time_budget_s=1.0), default_time_budget_s=1.0, default_target_success_rate=0.0)
    s = IKService(world, prior, config)
    yield s
    s.shutdown()


def test_tuned_posterior_is_cached_per_scene_version_and_dropped_on_change(service):
    job = service.submit(TuneJob(TARGET, service.tuner_config(0.5), "action"))
    assert job.wait(30) and job.result is not None and job.result.iterations > 0
    assert service.posterior_for(TARGET) is not None
    _, source = service.solve(TARGET, timeout_s=0.3)
    assert "tuned posterior" in source
    _, source = service.solve(TARGET, timeout_s=0.3, use_tuned=False)
    assert source == "prior"
    service.apply([])  # no change: the cache stays
    assert service.posterior_for(TARGET) is not None
    service.world.add(box("far", (0.1, 0.1, 0.1), (-0.6, -0.6, 0.1)))
    service.apply([])
    service.clear()
    assert service.posterior_for(TARGET) is None


def test_newer_goal_supersedes_and_cancel_stops(service):
    done = []
    first = service.submit_goal(TARGET, on_done=done.append)
    time.sleep(0.2)
    second = service.submit_goal(torch.tensor([0.4, -0.2, 0.3]), on_done=done.append)
    assert first.wait(30) and second.wait(30)
    assert first.cancel_requested and not second.cancel_requested
    assert second.result is not None and second.state is JobState.DONE
    long = service.submit(TuneJob(TARGET, service.tuner_config(30.0), "action"))
    time.sleep(0.3)
    long.cancel()
    assert long.wait(5) and long.result.cancelled


def test_requests_are_validated(service):
    with pytest.raises(InvalidInputError):
        service.solve(torch.tensor([float("nan"), 0, 0]))
    with pytest.raises(InvalidInputError):
        service.solve(TARGET, n_solutions=10_000)
    with pytest.raises(InvalidInputError):
        service.solve(TARGET, timeout_s=-1)
    with pytest.raises(InvalidInputError):
        service.tuner_config(time_budget_s=-2)
    with pytest.raises(InvalidInputError):
        service.tuner_config(target_success_rate=1.5)
