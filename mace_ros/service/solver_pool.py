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
        message to each member for all of its share."""
        live = self._live()
        if not live:
            raise SolverProcessError(self.members[0].dead or "no solver process is running")
        load = {id(member): member.active for member in live}
        shares: dict[int, list] = {id(member): [] for member in live}
        for entry in requests:
            member = min(live, key=lambda m: load[id(m)])
            load[id(member)] += 1
            shares[id(member)].append(entry)
        for member in live:
            if shares[id(member)]:
                member.admit_many(shares[id(member)])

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
