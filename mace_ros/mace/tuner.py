"""MACE: model adaptation with the cross-entropy method (Algorithm 1 of Krupnik et al., CoRL 2023).

Each iteration samples N from the current model, scores them with a simulator, keeps the top
floor(qN) (scores >= delta) and takes M Adam steps maximising their log-likelihood. The importance-
sampling objective of the paper's Eq. 2 is available as the baseline. The tuner works on a deep copy:
the model it is given is never modified.
"""

from __future__ import annotations

import copy
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal, Protocol

import torch
from torch import nn

from mace_ros.errors import InvalidInputError


@dataclass(frozen=True)
class Scores:
    """A score function's verdict on a batch: score in [0, 1], validity, optional task error."""

    score: torch.Tensor  # (N,)
    valid: torch.Tensor  # (N,) bool: e.g. collision-free
    error: torch.Tensor | None = None  # (N,) e.g. tip distance in metres


ScoreFn = Callable[[torch.Tensor], Scores]


class BoundedScore(Protocol):
    """A score with a cheap upper bound: the tuner then scores only what can enter the elite.

    The elite is still the top floor(qN) by score; the success rate is estimated on a random
    subset of the batch (`TunerConfig.success_sample`).
    """

    def __call__(self, x: torch.Tensor) -> Scores: ...
    def upper_bound(self, x: torch.Tensor) -> torch.Tensor: ...


@dataclass(frozen=True)
class Progress:
    iteration: int
    success_rate: float
    elite_threshold: float
    best_error: float
    mean_score: float
    elapsed_s: float


@dataclass(frozen=True)
class TunerConfig:
    n_samples: int = 256  # N
    quantile: float = 1 / 16  # q
    steps_per_iteration: int = 4  # M
    lr: float = 5e-4
    max_iterations: int = 0  # 0: no cap, the time budget rules
    time_budget_s: float = 3.0
    target_success_rate: float = 0.0  # > 0: stop once a batch reaches it (with target_mean_score)
    target_mean_score: float = 0.0
    objective: Literal["mace", "is"] = "mace"
    seed: int = 0
    success_sample: int = 64  # with a BoundedScore: samples scored to estimate the success rate

    def validate(self) -> None:
        if self.n_samples < 1 or self.n_samples > 1_000_000:
            raise InvalidInputError(f"n_samples must be in [1, 1e6], got {self.n_samples}")
        if not 0 < self.quantile <= 1 or math.floor(self.quantile * self.n_samples) < 1:
            raise InvalidInputError(f"quantile {self.quantile} keeps no sample out of {self.n_samples}")
        if self.steps_per_iteration < 1 or not self.lr > 0 or self.max_iterations < 0:
            raise InvalidInputError("steps_per_iteration and lr must be positive, max_iterations non-negative")
        if not self.time_budget_s > 0 and self.max_iterations == 0:
            raise InvalidInputError("a tuning run needs a positive time budget or an iteration cap")
        if not 0 <= self.target_success_rate <= 1 or self.objective not in ("mace", "is"):
            raise InvalidInputError("target_success_rate must be in [0, 1] and objective 'mace' or 'is'")


@dataclass
class TuneResult:
    model: nn.Module
    iterations: int
    elapsed_s: float
    success_rate: float  # of the last batch
    mean_score: float
    reached_target: bool
    cancelled: bool
    history: list[Progress] = field(default_factory=list)


class MaceTuner:
    """Runs MACE on a copy of a model; `cancel()` may be called from any thread, even before `tune`
    starts (a cancelled tuner stays cancelled: use one per run)."""

    def __init__(self, config: TunerConfig = TunerConfig()):
        config.validate()
        self.config = config
        self._cancel = threading.Event()

    def cancel(self) -> None:
        self._cancel.set()

    def tune(
        self,
        model: nn.Module,
        score_fn: ScoreFn,
        on_progress: Callable[[Progress], None] | None = None,
        pause: Callable[[], None] | None = None,
    ) -> TuneResult:
        """Tune a copy of `model`: any nn.Module with `sample(n, generator)` and a differentiable `log_prob(x)`.

        `pause()` is called before each iteration and each Adam step; it may block, e.g. while a
        server has requests to answer: tuning then yields the interpreter to them. Time spent
        paused counts against the time budget.
        """
        cfg = self.config
        pause = pause or _no_pause
        tuned = copy.deepcopy(model).train().requires_grad_(True)  # the model may be a frozen prior
        reference = model if cfg.objective == "is" else None  # p(x; theta_0) for the IS weights
        optimizer = torch.optim.Adam(tuned.parameters(), lr=cfg.lr, fused=True)
        # The budget counts from here: a process's first optimiser pays a one-off import cost
        # (seconds) that would otherwise eat a short budget whole.
        start = time.perf_counter()
        gen = torch.Generator(device=next(tuned.parameters()).device).manual_seed(cfg.seed)
        n_elite = math.floor(cfg.quantile * cfg.n_samples)
        history: list[Progress] = []
        iteration, success, mean_score, reached = 0, 0.0, 0.0, False
        while not self._cancel.is_set():
            if cfg.max_iterations and iteration >= cfg.max_iterations:
                break
            if cfg.time_budget_s > 0 and time.perf_counter() - start >= cfg.time_budget_s:
                break
            pause()
            if self._cancel.is_set():
                break
            x = tuned.sample(cfg.n_samples, generator=gen)
            iteration += 1
            if hasattr(score_fn, "upper_bound") and cfg.objective == "mace":
                elite, delta, success, mean_score, best_error = self._bounded_elite(x, score_fn, n_elite, gen)
            else:
                scores = score_fn(x)
                success = scores.valid.float().mean().item()
                mean_score = scores.score.mean().item()
                elite = torch.argsort(scores.score, descending=True, stable=True)[:n_elite]
                delta = scores.score[elite[-1]].item()
                has_error = scores.error is not None and scores.valid.any()
                best_error = scores.error[scores.valid].min().item() if has_error else math.inf
            progress = Progress(iteration, success, delta, best_error, mean_score, time.perf_counter() - start)
            history.append(progress)
            if on_progress is not None:
                on_progress(progress)
            if cfg.target_success_rate > 0 and success >= cfg.target_success_rate and mean_score >= cfg.target_mean_score:
                reached = True
                break
            if cfg.objective == "mace":
                self._fit_elite(tuned, optimizer, x[elite], pause)
            else:
                self._fit_importance_weighted(tuned, reference, optimizer, x, scores.score, pause)
        return TuneResult(
            tuned.eval(), iteration, time.perf_counter() - start, success, mean_score, reached, self._cancel.is_set(), history
        )

    def _bounded_elite(
        self, x: torch.Tensor, score_fn: BoundedScore, n_elite: int, gen: torch.Generator
    ) -> tuple[torch.Tensor, float, float, float, float]:
        """Top-n_elite indices by score, scoring candidates in order of their upper bound.

        Once n_elite valid samples are found, no unscored sample can beat them (its bound is lower).
        """
        bound = score_fn.upper_bound(x)
        order = torch.argsort(bound, descending=True, stable=True)
        valid = torch.zeros(len(x), dtype=torch.bool, device=x.device)
        score = torch.zeros(len(x), device=x.device)
        scored = torch.zeros(len(x), dtype=torch.bool, device=x.device)
        best_error = math.inf

        def evaluate(idx: torch.Tensor) -> None:
            nonlocal best_error
            result = score_fn(x[idx])
            valid[idx], score[idx], scored[idx] = result.valid, result.score, True
            if result.error is not None and result.valid.any():
                best_error = min(best_error, result.error[result.valid].min().item())

        start, chunk = 0, max(2 * n_elite, 16)
        while int(valid.sum()) < n_elite and start < len(order):
            evaluate(order[start : start + chunk])
            start += chunk
        ranked_valid = order[valid[order]][:n_elite]
        if len(ranked_valid) < n_elite:  # fewer valid than the quantile: delta is 0, fill with the closest
            rest = order[~valid[order]][: n_elite - len(ranked_valid)]
            elite, delta = torch.cat([ranked_valid, rest]), 0.0
        else:
            elite, delta = ranked_valid, score[ranked_valid[-1]].item()
        m = min(self.config.success_sample or len(x), len(x))
        subset = torch.randperm(len(x), generator=gen, device=x.device)[:m]
        missing = subset[~scored[subset]]
        if len(missing):
            evaluate(missing)
        return elite, delta, valid[subset].float().mean().item(), score[subset].mean().item(), best_error

    def _fit_elite(self, tuned: nn.Module, optimizer: torch.optim.Optimizer, elite: torch.Tensor, pause: Callable[[], None]) -> None:
        """Eq. 3: maximise sum over samples with S >= delta of log p(x; theta), M Adam steps."""
        for _ in range(self.config.steps_per_iteration):
            pause()
            optimizer.zero_grad(set_to_none=True)
            (-tuned.log_prob(elite).mean()).backward()
            optimizer.step()

    def _fit_importance_weighted(
        self, tuned: nn.Module, reference: nn.Module, optimizer: torch.optim.Optimizer, x: torch.Tensor, score: torch.Tensor,
        pause: Callable[[], None],
    ) -> None:
        """Eq. 2: (1/N) sum p(x;theta_0)/p(x;theta_{t-1}) S(x) log p(x;theta), x ~ p(x;theta_{t-1})."""
        with torch.no_grad():
            log_w = reference.log_prob(x) - tuned.log_prob(x)
            weight = torch.exp(log_w.clamp(max=30.0)) * score  # clamp: keep one outlier from overflowing
        for _ in range(self.config.steps_per_iteration):
            pause()
            optimizer.zero_grad(set_to_none=True)
            (-(weight * tuned.log_prob(x)).mean()).backward()
            optimizer.step()


def _no_pause() -> None:
    """The default `pause`: never wait."""
