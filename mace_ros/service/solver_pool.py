"""Several solver processes behind the one interface the service steps: a request goes to the one
with the fewest requests in flight, every scene change to all of them, in order.

Why: one solver process is one core. Under load it is the bottleneck while the node's own core idles
(eight closed-loop clients on two cores: the solver at 100 % of its core, the node and the clients at
0.2 each), so batching more requests into it could not raise goodput to twice one client's. A
request alone still goes to the first process (on a core of its own), so a light load is served as
before; the others take the overflow, each with its own batch, and a copy of a one-answer request
that is slow to answer (a hedge).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from mace_ros.ik.solver import SceneModel, SolveOptions, SolveRequest, SolveResult
from mace_ros.service.solver_process import EngineSpec, SolverProcess, SolverProcessError

STEP_WAIT_S = 0.05  # the longest the service's `step` waits: an answer or a new request (`wake`) ends it sooner
# A one-answer request not answered after this long gets a copy on an idle member (a hedged request):
# most are answered sooner (medians 4-9 ms) and cost nothing more; a slow one, in a tight scene, gets a
# second independent search. Racing every request from the start took the node's own core from its
# replies (position medians 1-2 ms higher).
HEDGE_AFTER_S = 0.01
HEDGE_MIN_LEFT_S = 0.02  # a copy that would have less time than this is not sent


class SolverPool:
    """`SolverProcess`es started together from one spec each; the service sees one solver."""

    def __init__(self, specs: Sequence[EngineSpec], start_timeout_s: float = 120.0):
        assert specs, "a pool needs at least one solver process"
        self._wake = threading.Event()  # any member's answer or failure, or a new request (`wake`)
        members: list[SolverProcess] = []
        try:
            for spec in specs:  # started together, then waited for: a node's start-up pays one warm-up, not n
                members.append(SolverProcess(spec, self._wake))
            for member in members:
                member.wait_ready(start_timeout_s)
        except BaseException:
            for member in members:
                member.close()
            raise
        self.members = members
        self._reported: set[int] = set()  # members whose death a `step` has raised already
        self._hedges: list[_Hedge] = []  # one-answer requests that get a copy if they are not answered soon

    # ---- the BatchSolver interface ------------------------------------------------------------
    @property
    def active(self) -> int:
        return sum(member.active for member in self.members)

    @property
    def options(self) -> SolveOptions:
        return self.members[0].options

    @options.setter
    def options(self, options: SolveOptions) -> None:
        for member in self._live():
            member.options = options

    def admit_many(self, requests: Sequence[tuple[SolveRequest, Callable[[SolveResult], None]]]) -> None:
        """Each to the live member with the fewest in flight, counting those this call gave it; one
        message to each member for all of its share. A one-answer request with time to spare gets a
        hedge (`_Race`): a copy for an idle member if it is not answered within HEDGE_AFTER_S."""
        live = self._live()
        if not live:
            raise SolverProcessError(self.members[0].dead or "no solver process is running")
        load = {id(member): member.active for member in live}
        shares: dict[int, list] = {id(member): [] for member in live}
        hedged: list[tuple[_Hedge, int]] = []  # (hedge, its index in its member's share)
        due = time.monotonic() + HEDGE_AFTER_S
        for request, on_done in requests:
            member = min(live, key=lambda m: load[id(m)])
            load[id(member)] += 1
            # Not a batch's goals (`rows` set): they are throughput, and there is no idle member to take a copy.
            if len(live) > 1 and request.n_solutions == 1 and request.rows is None and request.deadline - due >= HEDGE_MIN_LEFT_S:
                race = _Race(on_done)
                hedged.append((_Hedge(request, race, member, due), len(shares[id(member)])))
                on_done = race.entrant(0)
            shares[id(member)].append((request, on_done))
        rids = {id(member): member.admit_many(shares[id(member)]) for member in live if shares[id(member)]}
        for hedge, i in hedged:
            hedge.race.entered(0, hedge.member, rids[id(hedge.member)][i])
            self._hedges.append(hedge)

    def _send_hedges(self, now: float) -> float | None:
        """Send the hedges that are due to an idle member while the request is the only one in flight
        (else dropped: under load a copy would take a core from other requests, and a member is idle
        only for a moment); the time until the next is due (None: none pending)."""
        waiting = []
        idle_members = [m for m in self._live() if m.active == 0] if self.active <= 1 else []
        for hedge in self._hedges:
            if hedge.race.answered:
                continue
            if hedge.due > now:
                waiting.append(hedge)
                continue
            idle = next((m for m in idle_members if m is not hedge.member), None)
            if idle is not None and hedge.race.hedge():
                hedge.race.entered(1, idle, idle.admit_many([(hedge.request, hedge.race.entrant(1))])[0])
        self._hedges = waiting
        return min((hedge.due for hedge in waiting), default=None)

    def wake(self) -> None:
        self._wake.set()

    def step(self) -> None:
        """Wait for an answer or a `wake`; raise a member's failure, and each member's death once
        (its requests in flight are lost: the service answers them with the error)."""
        for i, member in enumerate(self.members):
            if member.dead and i not in self._reported:
                self._reported.add(i)
                raise SolverProcessError(member.dead)
        if not self._live():
            raise SolverProcessError(self.members[0].dead)
        now = time.monotonic()
        due = self._send_hedges(now)
        self._wake.wait(STEP_WAIT_S if due is None else min(STEP_WAIT_S, max(0.0, due - now)))
        self._wake.clear()
        self._send_hedges(time.monotonic())
        for member in self.members:
            failure = member.take_failure()
            if failure:
                raise SolverProcessError(failure)

    def abandon(self) -> None:
        self._hedges = []
        for member in self.members:
            member.abandon()

    # ---- the scene, mirrored in every member ----------------------------------------------------
    def apply(self, edits: Sequence) -> None:
        for member in self.members:
            member.apply(edits)

    def clear(self) -> None:
        for member in self.members:
            member.clear()

    def set_padding(self, padding: float) -> None:
        for member in self.members:
            member.set_padding(padding)

    def set_scene_model(self, scene_model: SceneModel) -> None:
        for member in self.members:
            member.set_scene_model(scene_model)

    def close(self) -> None:
        for member in self.members:
            member.close()

    def _live(self) -> list[SolverProcess]:
        return [member for member in self.members if not member.dead]


@dataclass
class _Hedge:
    request: SolveRequest
    race: "_Race"
    member: SolverProcess  # the one solving the first copy
    due: float  # time.monotonic() when the copy is sent, unless answered by then


class _Race:
    """One request solved by one member, and by a second if it is hedged (`hedge`): the first SUCCESS
    answers it (else the last answer of those sent, the more complete one), and a copy still running
    is told to stop. Why: a request in a tight scene is won by the first of its candidates to pass, so
    a second independent search finds one sooner (the slot: more goals within 0.1 s, quiet and beside
    a CPU-bound process); only an idle member takes a copy."""

    def __init__(self, on_done: Callable[[SolveResult], None]):
        self._on_done = on_done
        self._lock = threading.Lock()
        self.answered = False
        self._sent = 1
        self._results: list[SolveResult | None] = [None, None]
        self._entrants: dict[int, tuple[SolverProcess, int]] = {}

    def entrant(self, index: int) -> Callable[[SolveResult], None]:
        return lambda result: self._finished(index, result)

    def hedge(self) -> bool:
        """A second copy is about to be sent (False: answered already, send none)."""
        with self._lock:
            if self.answered:
                return False
            self._sent = 2
            return True

    def entered(self, index: int, member: SolverProcess, rid: int) -> None:
        """Copy `index` runs on `member` as `rid`; if the race was won meanwhile, it stops now."""
        with self._lock:
            self._entrants[index] = (member, rid)
            stop = self.answered and self._results[index] is None
        if stop:
            member.cancel(rid)

    def _finished(self, index: int, result: SolveResult) -> None:
        with self._lock:
            self._results[index] = result
            done = sum(r is not None for r in self._results)
            if self.answered or not (result.ok or done >= self._sent):
                return
            self.answered = True
            others = [self._entrants[k] for k in self._entrants if k != index and self._results[k] is None]
        for member, rid in others:
            member.cancel(rid)
        self._on_done(result)
