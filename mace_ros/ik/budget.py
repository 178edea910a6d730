"""A request's time and how the solver spends it: one budget made at the edge, stage costs measured as it runs.

Why one place: a deadline cut in several layers (a reply margin, a start-by time, an overrun guard,
gates on a running step time) leaves no time at all on a slower or busier core, where each cut is
larger. So the edge makes a `TimeBudget` once from the request's
timeout (what is kept for the reply's trip back is part of it), and the solver sizes each stage from
`StageCosts`, per-unit costs it measures on the machine it runs on, under the load it runs under.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

REPLY_RESERVE_S = 0.02  # of a request's timeout (at most a fifth of it), kept for the answer's trip back
REPLY_RESERVE_SHARE = 0.2
# The mean follows the level; the worst recent call says how much longer one may take: on a core
# shared with other work (or an interpreter lock shared with other threads), a call overruns its
# mean by the time its thread was not running, which does not scale with the call's size.
OVERRUN_HALF_LIFE_S = 0.5  # a one-off preemption is forgotten in seconds; contention renews it
MAX_OVERRUN_S = 0.1


@dataclass(frozen=True)
class TimeBudget:
    """When a request arrived, how long its caller waits, and by when the solver must have answered."""

    received: float  # time.monotonic() when the request arrived
    timeout_s: float
    reply_reserve_s: float = 0.0  # the end of the timeout, kept for serialising and sending the answer

    @classmethod
    def starting(cls, timeout_s: float, received: float | None = None, reply_reserve_s: float = REPLY_RESERVE_S) -> TimeBudget:
        """The budget of a request that arrived at `received` (default: now)."""
        assert timeout_s > 0, timeout_s
        received = time.monotonic() if received is None else received
        return cls(received, timeout_s, min(reply_reserve_s, REPLY_RESERVE_SHARE * timeout_s))

    @property
    def deadline(self) -> float:
        """`time.monotonic()` by which the answer leaves the solver."""
        return self.received + self.timeout_s - self.reply_reserve_s


class ReplyCost:
    """What building and sending one answer of a many-goal reply costs, per goal: a batch's reply
    reserve grows with its goals. 1,000 full-pose answers overran a 0.5 s timeout by 50-80 ms with the
    fixed 20 ms reserve. The edge times its own building of each reply (the running mean per goal);
    serialising and sending the message, which it cannot time, is taken as as much again."""

    def __init__(self, per_goal_s: float = 5e-5, rate: float = 0.3):
        self.per_goal_s, self.rate = per_goal_s, rate

    def observe(self, goals: int, seconds: float) -> None:
        if goals > 0 and seconds >= 0:
            self.per_goal_s += self.rate * (seconds / goals - self.per_goal_s)

    def reserve_s(self, goals: int, base_s: float) -> float:
        """The reply reserve for a reply of `goals` answers (TimeBudget caps it at a share of the timeout)."""
        return base_s + 2.0 * self.per_goal_s * goals


class LinearCost:
    """seconds = scale x (fixed + per_unit x units): a stage's cost, its shape measured once, its level
    followed online.

    What moves from machine to machine, and from minute to minute on a busy one, is mostly the level
    (a slower core, a share of one): one factor, the geometric running mean of measured / predicted,
    is always well posed, whatever sizes the stage runs at. One call moves it by at most `max_jump`,
    so that a one-off slow call (a cold cache, a preemption) does not shut the solver's gates.
    """

    def __init__(self, fixed_s: float, per_unit_s: float, rate: float = 0.1, max_jump: float = 2.0):
        assert fixed_s >= 0 and per_unit_s >= 0 and fixed_s + per_unit_s > 0
        self.fixed_s, self.per_unit_s, self.rate, self.max_jump = fixed_s, per_unit_s, rate, max_jump
        self._log_scale = 0.0
        self._overrun = (0.0, 0.0)  # (seconds, when): the largest recent measured less predicted

    @property
    def scale(self) -> float:
        return math.exp(self._log_scale)

    def observe(self, units: float, seconds: float) -> None:
        predicted = self(units)
        if predicted <= 0 or not seconds > 0:
            return
        jump = math.log(self.max_jump)
        self._log_scale += max(-jump, min(jump, self.rate * math.log(seconds / predicted)))
        self._overrun = (max(min(MAX_OVERRUN_S, seconds - predicted), self.overrun_s), time.monotonic())

    @property
    def overrun_s(self) -> float:
        """The worst recent overrun, halved every OVERRUN_HALF_LIFE_S since it was last renewed."""
        seconds, when = self._overrun
        return seconds * 0.5 ** ((time.monotonic() - when) / OVERRUN_HALF_LIFE_S)

    def __call__(self, units: float) -> float:
        return self.scale * self.shape(units)

    def shape(self, units: float) -> float:
        """The cost at scale 1: what a measured time is divided by to read the level it ran at."""
        return self.fixed_s + self.per_unit_s * units

    def units_in(self, seconds: float, scale: float | None = None) -> float:
        """How many units fit in `seconds` at `scale` (default: the level followed so far); inf if none cost."""
        if self.per_unit_s <= 0:
            return math.inf
        return (seconds / (self.scale if scale is None else scale) - self.fixed_s) / self.per_unit_s


class SolveTime:
    """How long a request takes from its first candidate rows to its first verified answer: a running
    mean and mean deviation over answered requests. A request is shed only when even a quick solve,
    the mean less the deviation, would not fit its time left: that much is certain."""

    def __init__(self, mean_s: float = 0.03, deviation_s: float = 0.01, rate: float = 0.1):
        self.mean_s, self.deviation_s, self.rate = mean_s, deviation_s, rate

    def observe(self, seconds: float) -> None:
        self.deviation_s += self.rate * (abs(seconds - self.mean_s) - self.deviation_s)
        self.mean_s += self.rate * (seconds - self.mean_s)

    @property
    def needed_s(self) -> float:
        """A quick solve: what a request's time left must hold for it to be worth starting."""
        return max(self.mean_s - self.deviation_s, 0.25 * self.mean_s)


@dataclass
class StageCosts:
    """What each stage of a solve costs on this machine now, per unit of its work.

    The defaults were measured on a 2-core 2.x GHz VM (one torch thread); the solver measures every
    stage as it runs and the fit replaces them within a few requests.
    """

    sample: LinearCost  # a sampling pass with its FK screen, per candidate drawn
    iterate: LinearCost  # one refinement iteration, per candidate row
    check: LinearCost  # exact checks on the meshes, per configuration
    solve: SolveTime  # a request, from its first rows to its first answer

    @classmethod
    def defaults(cls) -> StageCosts:
        # Sampling: 16 draws 2.1 ms, 128 draws 6.2 ms (`bench speed`): the pass is mostly per draw, so
        # a busier core (whose matmuls slow down per row) scales the part that grows.
        return cls(LinearCost(0.0015, 4e-5), LinearCost(0.0025, 2e-5), LinearCost(0.001, 2e-4), SolveTime())

    @property
    def overrun_s(self) -> float:
        """How much longer than measured a refinement step (its sampling pass and iteration) may take now."""
        return max(self.sample.overrun_s, self.iterate.overrun_s)

    def final_reserve(self, rows: int, checks: int) -> float:
        """Time kept at the end of a request: one probe of its rows and exact checks of `checks` of them."""
        return self.iterate(rows) + self.check(checks)

    def draw_size(self, time_s: float, least: int, most: int) -> int:
        """How many candidates one sampling pass may draw in `time_s`, within [least, most]."""
        return max(least, min(most, int(min(most, self.sample.units_in(time_s)))))
