"""Scene models: the prior fine-tuned for the scene in force (`mace/scene_tuner.py`), kept while the
scene stays, warm-started across a small change and published to the solver.

Why here: the service knows when the scene changes and what requests ask; the tuner knows neither.
A model is published only when it makes measurably more of its validation targets' raw samples into
valid answers than the prior does (by two standard errors of the difference, `serving_margin`); where the
prior's validation samples almost never do (a hard scene), on the tuning's own fresh draws, which hold
thousands of samples of each (`FreshDraws`). Where the prior already
does as well (an easy scene), an equal model would only cost time (the shelf: 0.78 -> 0.85 valid over
120 s of tuning, medians 5.6-5.8 -> 7.7 ms), so requests keep the prior there. The solver still
draws a share from the prior.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import torch

from mace_ros.ik.refine import RefineOptions
from mace_ros.ik.solver import SceneModel
from mace_ros.mace.scene_tuner import (NEAR_OBSTACLES, FreshDraws, Region, SceneProgress, SceneTuneConfig, SceneTuner,
                                       SceneTuneRun, Targets, mixed_targets, region_around, region_targets)
from mace_ros.prior.model import AutoregressiveGMM
from mace_ros.world.collision import CollisionWorld, Scene
from mace_ros.world.exact import ExactChecker

RECENT_KEPT = 256  # recent requests' targets the background run trains near


@dataclass(frozen=True)
class SceneTuningConfig:
    enabled: bool = True  # tune each scene that stays, in the background
    budget_s: float = 120.0  # background tuning per scene version
    settle_s: float = 3.0  # how long a scene must stay unchanged before background tuning starts
    slice_s: float = 2.0  # tuning between two publishes (and two looks at the tune queue)
    # How much higher than the prior's a model's validation success must be for the model to serve;
    # None: `serving_margin`, two standard errors of the difference (the validation set is small, its figures noisy).
    publish_margin: float | None = None
    tuner: SceneTuneConfig = SceneTuneConfig()


@dataclass(frozen=True)
class SceneTuneOutcome:
    """What one call of `SceneModels.tune` did: validation success before and after, on its own targets."""

    success_before: float
    success_after: float
    iterations: int
    elapsed_s: float
    scene_version: int
    published: bool  # this call's model serves
    serving: bool  # a scene model (this call's or an earlier one's) serves the scene version when it ends
    judged_on: str = "validation"  # what the serving decision compared: "validation", or "fresh draws" where that is too sparse


def serving_margin(a: float, b: float, n: int) -> float:
    """Two standard errors of the difference of two shares of `n` samples each, with one success and one
    failure added to each (Agresti-Caffo): where both shares are 0 (or 1) the plain estimate is 0, and a
    model would serve on no evidence."""
    spread = 0.0
    for share in (a, b):
        p = (share * n + 1) / (n + 2)
        spread += p * (1 - p) / (n + 2)
    return 2.0 * math.sqrt(spread)


@dataclass
class _Validation:
    """One region's validation targets in the scene in force, and the shares of raw samples that refine into
    valid answers there: the prior's, and the served scene model's (None: not measured for this model)."""

    targets: Targets
    prior_success: float | None = None
    served_success: float | None = None


def _label(warm: SceneTuneRun | None) -> str:
    """What a run started from: the prior, or the scene model of the run it continues."""
    return "prior" if warm is None else f"scene model (scene {warm.scene.version})"


class SceneModels:
    """The scene models of the scene in force, one per kind (position, full pose)."""

    def __init__(self, world: CollisionWorld, prior: AutoregressiveGMM, pose_prior: AutoregressiveGMM | None,
                 publish: Callable[[SceneModel], None], refine_options: RefineOptions, checker: ExactChecker,
                 config: SceneTuningConfig = SceneTuningConfig()):
        self.world, self.robot = world, world.robot
        self._priors = {False: prior, True: pose_prior or prior}
        self._publish, self._checker = publish, checker
        self.config = config
        self.tuner = SceneTuner(self.robot, refine_options, config.tuner)
        self._lock = threading.Lock()
        self._published = threading.Condition(self._lock)
        self._runs: dict[bool, SceneTuneRun] = {}  # for the scene in force
        self._warm: dict[bool, SceneTuneRun] = {}  # the last scene's runs, to start from after a small change
        self._served: dict[bool, SceneModel] = {}
        # Per (scene version, kind, region; None: the default one): its validation targets and what the
        # prior and the served model make of them, measured once, not again every slice.
        self._validations: dict[tuple[int, bool, Region | None], _Validation] = {}
        self._recent: deque[Targets] = deque(maxlen=RECENT_KEPT)
        self._changed_at = time.monotonic()
        self._background_s = 0.0  # spent on the scene in force

    # ---- what the service tells it -----------------------------------------------------------
    def record(self, target: torch.Tensor, rotation: torch.Tensor | None) -> None:
        """A request's target in the scene in force (background tuning trains near it)."""
        self._recent.append(Targets(target.reshape(1, 3).cpu(), None if rotation is None else rotation.reshape(1, 3, 3).cpu()))

    def scene_changed(self, small: bool) -> None:
        """A new scene version: after a small change (an object added or moved) the next run starts from
        the last scene model, otherwise from the prior; the old models stop serving (the solver serves a
        model only in its own version)."""
        with self._lock:
            self._warm = dict(self._runs) if small else {}
            self._runs, self._served, self._validations = {}, {}, {}
            if not small:
                self._recent.clear()
            self._changed_at = time.monotonic()
            self._background_s = 0.0

    # ---- what it says ------------------------------------------------------------------------
    def served(self, full_pose: bool) -> SceneModel | None:
        return self._served.get(full_pose)

    def wait_served(self, full_pose: bool, timeout: float) -> SceneModel | None:
        """The scene model serving the scene in force, waiting up to `timeout` s for one."""
        with self._published:
            self._published.wait_for(lambda: full_pose in self._served, timeout)
            return self._served.get(full_pose)

    def starts_from(self, full_pose: bool) -> str:
        """What the next run for the scene in force starts from: the prior or the last scene's model."""
        with self._lock:
            run = self._runs.get(full_pose)
            return run.start_label if run is not None else _label(self._warm.get(full_pose))

    def background_wait(self) -> float | None:
        """Seconds until background tuning is due (0: now); None when it is not (off, spent, no obstacles)."""
        cfg = self.config
        if not cfg.enabled or self._background_s >= cfg.budget_s or not self.world.scene.obstacles:
            return None
        return max(0.0, self._changed_at + cfg.settle_s - time.monotonic())

    # ---- tuning (the service's tuning thread) ------------------------------------------------
    def background(self, pause: Callable[[], None], stop: Callable[[], bool]) -> None:
        """One slice of background tuning on the default region, near the recent requests' targets."""
        started = time.monotonic()
        self.tune(False, min(self.config.slice_s, self.config.budget_s - self._background_s), None, pause, stop)
        self._background_s += time.monotonic() - started

    def tune(self, full_pose: bool, seconds: float, region: Region | None, pause: Callable[[], None], stop: Callable[[], bool],
             on_progress: Callable[[SceneProgress], None] | None = None, slices: int = 1) -> SceneTuneOutcome:
        """Tune the scene model of `full_pose`'s kind for `seconds` on `region`'s targets (None: the
        default region near the obstacles, and near recent requests), in `slices` parts, publishing
        after each part that validates and telling `on_progress` the validation success. Success before
        and after are on validation targets of that region, drawn once and never trained on."""
        scene = self.world.scene
        default = region is None
        key = (scene.version, full_pose, region)
        region = region or region_around(scene)
        near = NEAR_OBSTACLES if default else None
        if region is None:  # no obstacles: nothing in the scene to learn
            return SceneTuneOutcome(0.0, 0.0, 0, 0.0, scene.version, False, False)
        cfg = self.tuner.config
        run = self._run(full_pose, scene)
        check = self._verify(scene)
        validation = self._validations.get(key)
        if validation is None:
            targets = region_targets(self.robot, scene, region, cfg.validation_targets, full_pose,
                                     torch.Generator().manual_seed(cfg.seed + 7919 * scene.version + 1), near)
            validation = _Validation(targets)

        def success(model: AutoregressiveGMM) -> float:
            return self.tuner.raw_success(model, validation.targets, scene, check, pause,
                                          torch.Generator().manual_seed(cfg.seed + scene.version))

        if validation.prior_success is None:
            validation.prior_success = success(self._priors[full_pose])
        self._validations[key] = validation
        served = self._served.get(full_pose)
        if served is not None and validation.served_success is None:
            validation.served_success = success(served.model)
        prior_success = validation.prior_success
        before = prior_success if served is None else validation.served_success
        draw = mixed_targets(self.robot, scene, region, near, full_pose, list(self._recent) if default else [],
                             cfg.recent_share if default else 0.0)
        rows = cfg.validation_targets * cfg.validation_samples
        judged_on = "validation" if prior_success * rows >= cfg.rare_successes else "fresh draws"
        started, iterations, after, published = time.monotonic(), 0, before, False
        changed = lambda: stop() or self.world.version != scene.version  # noqa: E731 (read between iterations)
        for part in range(max(1, slices)):
            left = seconds - (time.monotonic() - started)
            if left <= 0 or changed():
                break
            mark = run.fresh
            iterations += self.tuner.tune(run, left / (max(1, slices) - part), draw, check, pause, stop=changed)
            if changed():
                break
            model = self.tuner.frozen(run)
            after = success(model)
            if on_progress is not None:
                on_progress(SceneProgress(run.iterations, after, time.monotonic() - started))
            if self._clears(prior_success, after, rows) if judged_on == "validation" else self._fresh_clears(run.fresh.since(mark)):
                published = self._serve(SceneModel(model, scene.version, full_pose,
                                                   f"scene model (scene {scene.version}, {run.iterations} iterations, {run.tuned_s:.0f} s)"))
                if published:  # what the newly served model makes of each region's targets is known for this one only
                    for other_key, other in self._validations.items():
                        if other_key[1] == full_pose:
                            other.served_success = None
                    validation.served_success = after
        serving = self._served.get(full_pose)
        return SceneTuneOutcome(before, after, iterations, time.monotonic() - started, scene.version, published,
                                serving is not None and serving.scene_version == scene.version, judged_on)

    def _clears(self, prior: float, model: float, rows: int) -> bool:
        margin = self.config.publish_margin if self.config.publish_margin is not None else serving_margin(prior, model, rows)
        return model >= prior + margin

    def _fresh_clears(self, draws: FreshDraws) -> bool:
        """The model's fresh draws beat the prior's, of the same slice and targets; a model trained since the
        first of them is at least as far along as they show."""
        return draws.own_rows > 0 and self._clears(draws.prior_share, draws.own_share, min(draws.own_rows, draws.prior_rows))

    def _run(self, full_pose: bool, scene: Scene) -> SceneTuneRun:
        with self._lock:
            run = self._runs.get(full_pose)
            if run is None or run.scene.version != scene.version:
                warm = self._warm.get(full_pose)
                start = warm.model if warm is not None else self._priors[full_pose]
                run = self._runs[full_pose] = self.tuner.start(start, self._priors[full_pose], scene, full_pose)
                run.start_label = _label(warm)
            return run

    def _serve(self, scene_model: SceneModel) -> bool:
        """Serve it, unless the scene changed meanwhile; whether it serves."""
        with self._lock:
            if scene_model.scene_version != self.world.version:
                return False
            self._served[scene_model.full_pose] = scene_model
            self._publish(scene_model)  # under the lock: a scene change cannot slip between the check and the solver's copy
            self._published.notify_all()
            return True

    def _verify(self, scene: Scene) -> Callable[[torch.Tensor], object]:
        return lambda q: self.world.verify(q, True, scene, self._checker)
