"""Several solver processes behind the one interface the service steps: a request goes to the one
with the fewest requests in flight, every scene change to all of them, in order.

Why: one solver process is one core. Under load it is the bottleneck while the node's own core idles
(eight closed-loop clients on two cores: the solver at 100 % of its core, the node and the clients at
0.2 each), so batching more requests into it could not raise goodput to twice one client's. A
request alone still goes to the first process (on a core of its own), so a light load is served as
before; the others take the overflow, each with its own batch.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence

from mace_ros.ik.solver import SceneModel, SolveOptions, SolveRequest, SolveResult
from mace_ros.service.solver_process import EngineSpec, SolverProcess, SolverProcessError

STEP_WAIT_S = 0.05  # the longest the service's `step` waits: an answer or a new request (`wake`) ends it sooner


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

    def admit(self, request: SolveRequest, on_done: Callable[[SolveResult], None]) -> None:
        """To the live member with the fewest requests in flight (the first of equals: a request
        alone always goes to the first, which has a core of its own)."""
        live = self._live()
        if not live:
            raise SolverProcessError(self.members[0].dead or "no solver process is running")
        min(live, key=lambda member: member.active).admit(request, on_done)

    def admit_many(self, requests: Sequence[tuple[SolveRequest, Callable[[SolveResult], None]]]) -> None:
        """Each to the live member with the fewest in flight, counting those this call gave it; one
        message to each member for all of its share. A one-answer request that leaves a member idle is
        also raced on it (`_Race`)."""
        live = self._live()
        if not live:
            raise SolverProcessError(self.members[0].dead or "no solver process is running")
        load = {id(member): member.active for member in live}
        shares: dict[int, list] = {id(member): [] for member in live}
        races: list[tuple[_Race, SolverProcess, int, SolverProcess, int]] = []  # (race, member, index in its share, ...)
        for request, on_done in requests:
            member = min(live, key=lambda m: load[id(m)])
            load[id(member)] += 1
            spare = next((m for m in live if m is not member and load[id(m)] == 0), None)
            if request.n_solutions == 1 and spare is not None:
                load[id(spare)] += 1
                race = _Race(on_done)
                races.append((race, member, len(shares[id(member)]), spare, len(shares[id(spare)])))
                shares[id(member)].append((request, race.entrant(0)))
                shares[id(spare)].append((request, race.entrant(1)))
            else:
                shares[id(member)].append((request, on_done))
        rids = {id(member): member.admit_many(shares[id(member)]) for member in live if shares[id(member)]}
        for race, first, i, second, j in races:
            race.entrants((first, rids[id(first)][i]), (second, rids[id(second)][j]))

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
        self._wake.wait(STEP_WAIT_S)
        self._wake.clear()
        for member in self.members:
            failure = member.take_failure()
            if failure:
                raise SolverProcessError(failure)

    def abandon(self) -> None:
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


class _Race:
    """One request solved by two members at once, for a core that would otherwise idle: the first
    SUCCESS answers it (else the later answer, the more complete one), and the other member is told
    to stop. Why: a request in a tight scene is won by the first of its candidates to pass, so two
    independent searches find one sooner (the slot beside a CPU-bound process: more of its goals
    within 0.1 s); a core given to other work is not taken from it (only idle members race)."""

    def __init__(self, on_done: Callable[[SolveResult], None]):
        self._on_done = on_done
        self._lock = threading.Lock()
        self._answered = False
        self._results: list[SolveResult | None] = [None, None]
        self._entrants: list[tuple[SolverProcess, int]] = []

    def entrant(self, index: int) -> Callable[[SolveResult], None]:
        return lambda result: self._finished(index, result)

    def entrants(self, first: tuple[SolverProcess, int], second: tuple[SolverProcess, int]) -> None:
        """The (member, request id) of each copy, once sent; an answer that came first cancels the other now."""
        with self._lock:
            self._entrants = [first, second]
            cancel = [self._entrants[k] for k in range(2) if self._answered and self._results[k] is None]
        for member, rid in cancel:
            member.cancel(rid)

    def _finished(self, index: int, result: SolveResult) -> None:
        with self._lock:
            self._results[index] = result
            if self._answered or not (result.ok or all(r is not None for r in self._results)):
                return
            self._answered = True
            other = self._entrants[1 - index] if self._entrants and self._results[1 - index] is None else None
        if other is not None:
            other[0].cancel(other[1])
        self._on_done(result)
