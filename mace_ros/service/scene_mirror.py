"""The scene as the service holds it: this process's collision world and, when the solver runs in a
process of its own, that process's copy, changed together so that both see the same edits in order."""

from __future__ import annotations

import threading
from collections.abc import Sequence

from mace_ros.service.solver_pool import SolverPool
from mace_ros.world.collision import CollisionWorld, Edit, changed_obstacles


class SceneMirror:
    def __init__(self, world: CollisionWorld, process: SolverPool | None):
        self.world = world
        self._process = process
        self._lock = threading.Lock()  # a change and its forwarding to the solver process, as one

    @property
    def version(self) -> int:
        return self.world.version

    def apply(self, edits: Sequence[Edit]) -> tuple[int, bool]:
        """Apply an atomic change: (the new version, whether it was small: one object added or moved,
        nothing removed, attached or detached, so a scene model may keep serving)."""
        with self._lock:
            before, held = self.world.obstacles(), set(self.world.attached())
            version = self.world.apply(edits)  # validated here: the solver process gets edits that apply
            if self._process is not None:
                self._process.apply(edits)
            after = self.world.obstacles()
            small = len(changed_obstacles(before, after)) <= 1 and set(before) <= set(after) and held == set(self.world.attached())
        return version, small

    def clear(self) -> int:
        with self._lock:
            version = self.world.clear()
            if self._process is not None:
                self._process.clear()
        return version

    def set_padding(self, padding: float) -> float:
        """The new clearance as the world keeps it (clamped to what it accepts)."""
        with self._lock:
            self.world.set_padding(padding)
            if self._process is not None:
                self._process.set_padding(self.world.padding)
        return self.world.padding
